"""Tier 1 language: the task catalogue (tasks/task_catalogue.py) and instruction checks (tasks/instructions.py)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
import yaml

from tasks.instructions import (
    InstructionCheck,
    TemplateMatch,
    check_instruction,
    draw_template,
    match_template,
    template_shares,
)
from tasks.modality_spec import load_modality_spec
from tasks.paths import CONF_ROOT
from tasks.simulate.language import TEMPLATES as SIM_TEMPLATES
from tasks.task_catalogue import (
    TaskCatalogue,
    TaskSpec,
    load_catalogue,
    modality_matrix,
    modality_matrix_markdown,
    template_slots,
)

CATALOGUE_PATH = CONF_ROOT / "language" / "tasks.yaml"
PICK_PLACE_TEMPLATES = {
    "pick_place/0": "pick up the {object} and place it on the {target}",
    "pick_place/1": "put the {object} on the {target}",
    "pick_place/2": "move the {object} onto the {target}",
    "pick_place/3": "place the {object} on top of the {target}",
}
SLOTS = {"object": "red block", "target": "blue coaster"}


@pytest.fixture(scope="module")
def catalogue() -> TaskCatalogue:
    return load_catalogue(CATALOGUE_PATH)


@pytest.fixture(scope="module")
def pick_place(catalogue: TaskCatalogue) -> TaskSpec:
    return catalogue.task("pick_place_block")


# --- the shipped catalogue ---------------------------------------------------------------------


def test_shipped_catalogue_loads(catalogue: TaskCatalogue):
    assert 15 <= len(catalogue.tasks) <= 30
    assert len(set(catalogue.ids)) == len(catalogue.ids)
    assert all(len(t.templates) >= 3 for t in catalogue.tasks)
    families = {t.family for t in catalogue.tasks}
    assert families == {"pick_place", "sorting", "tool_use", "articulated", "contact_rich", "multi_step"}


def test_pick_place_block_is_verbatim(pick_place: TaskSpec):
    assert pick_place.templates == PICK_PLACE_TEMPLATES
    assert list(pick_place.templates) == ["pick_place/0", "pick_place/1", "pick_place/2", "pick_place/3"]
    assert pick_place.slots == ("object", "target")
    assert pick_place.needs_language is True
    assert pick_place.family == "pick_place"
    assert pick_place.modalities.required == ("rgb_primary", "joint_positions", "gripper_width")
    assert pick_place.modalities.optional == ("rgb_wrist", "depth_primary", "joint_velocities", "force_torque")


def test_simulator_draws_from_the_catalogue(pick_place: TaskSpec):
    assert SIM_TEMPLATES == pick_place.templates


def test_modality_names_match_the_modality_spec(catalogue: TaskCatalogue):
    spec = load_modality_spec(CONF_ROOT / "modalities.yaml")
    for task in catalogue.tasks:  # every episode is rejected without the spec's required streams
        assert set(spec.required) <= set(task.modalities.required), task.id


def test_insertion_and_wiping_require_force_torque(catalogue: TaskCatalogue):
    contact = [t for t in catalogue.tasks if "insert" in t.id or "wipe" in t.id]
    assert {t.id for t in contact} == {"insert_peg", "insert_plug", "wipe_surface"}
    for task in contact:
        assert "force_torque" in task.modalities.required, task.id
    for task in catalogue.tasks:
        if task.family == "pick_place":
            assert "force_torque" in task.modalities.optional, task.id


def test_template_ids_unique_and_prefixed(catalogue: TaskCatalogue):
    ids = [tid for t in catalogue.tasks for tid in t.templates]
    assert len(ids) == len(set(ids))
    for task in catalogue.tasks:
        if task.id != "pick_place_block":
            assert all(tid.startswith(f"{task.id}/") for tid in task.templates), task.id


def test_every_shipped_template_round_trips(catalogue: TaskCatalogue):
    # Filling a template and matching it back must give the same template and slot values:
    # no template of a task is shadowed by another.
    for task in catalogue.tasks:
        values = {name: f"{name} thing {i}" for i, name in enumerate(task.slots)}
        for tid, template in task.templates.items():
            used = set(template_slots(template))
            m = match_template(task, template.format(**values))
            assert m == TemplateMatch(tid, {k: v for k, v in values.items() if k in used}), tid


# --- loader errors -----------------------------------------------------------------------------


def _task(task_id: str = "t_one", prefix: str | None = None, **over) -> dict:
    prefix = prefix or task_id
    base = {
        "id": task_id,
        "family": "pick_place",
        "needs_language": True,
        "slots": ["object", "target"],
        "templates": {
            f"{prefix}/0": "put the {object} on the {target}",
            f"{prefix}/1": "move the {object} onto the {target}",
            f"{prefix}/2": "place the {object} on top of the {target}",
        },
        "modalities": {"required": ["rgb_primary"], "optional": ["force_torque"]},
    }
    return base | over


def _write(tmp_path: Path, tasks: list[dict]) -> Path:
    p = tmp_path / "tasks.yaml"
    p.write_text(yaml.safe_dump({"version": 1, "tasks": tasks}, sort_keys=False))
    return p


def _load_error(path: Path, **kwargs) -> str:
    with pytest.raises(ValueError) as e:
        load_catalogue(path, **kwargs)
    return str(e.value)


def test_small_valid_catalogue_loads(tmp_path: Path):
    cat = load_catalogue(_write(tmp_path, [_task("t_one"), _task("t_two")]))
    assert cat.ids == ("t_one", "t_two")
    with pytest.raises(KeyError, match="unknown task id 'nope'"):
        cat.task("nope")


def test_duplicate_task_id(tmp_path: Path):
    p = _write(tmp_path, [_task("t_one"), _task("t_one", prefix="other")])
    msg = _load_error(p)
    assert msg == f"{p}: task 't_one': duplicate task id; task ids must be unique, rename one (in tasks.yaml)"


def test_duplicate_template_id_across_tasks(tmp_path: Path):
    p = _write(tmp_path, [_task("t_one"), _task("t_two", prefix="t_one")])
    msg = _load_error(p)
    assert str(p) in msg
    assert "task 't_two': template id 't_one/0' is already used by task 't_one'; rename it" in msg
    assert "template id 't_one/1'" in msg and "template id 't_one/2'" in msg


def test_template_with_undeclared_slot(tmp_path: Path):
    task = _task(slots=["object"])
    p = _write(tmp_path, [task])
    msg = _load_error(p)
    assert str(p) in msg
    assert "task 't_one': template 't_one/0' uses slot(s) ['target'] not in slots ['object']; declare them" in msg


def test_fewer_than_three_templates(tmp_path: Path):
    task = _task(templates={"t_one/0": "put the {object} on the {target}", "t_one/1": "move the {object}"})
    p = _write(tmp_path, [_task("t_zero"), task])
    msg = _load_error(p)
    assert msg == f"{p}: task 't_one': has 2 template(s), needs at least 3; add templates (in tasks.yaml)"


def test_unknown_modality(tmp_path: Path):
    p = _write(tmp_path, [_task(modalities={"required": ["rgb_primary", "lidar"], "optional": []})])
    msg = _load_error(p)
    assert str(p) in msg
    assert "task 't_one': unknown modality 'lidar'; use one of" in msg


def test_allowed_modalities_can_be_passed_in(tmp_path: Path):
    p = _write(tmp_path, [_task(modalities={"required": ["lidar"], "optional": []})])
    assert load_catalogue(p, allowed_modalities=["lidar"]).tasks[0].modalities.required == ("lidar",)
    msg = _load_error(p, allowed_modalities=["rgb_primary"])
    assert "unknown modality 'lidar'; use one of ['rgb_primary']" in msg


def test_modality_both_required_and_optional(tmp_path: Path):
    p = _write(tmp_path, [_task(modalities={"required": ["rgb_primary"], "optional": ["rgb_primary"]})])
    msg = _load_error(p)
    assert msg == (
        f"{p}: task 't_one': modality 'rgb_primary' is both required and optional; keep it in one list (in tasks.yaml)"
    )


def test_malformed_placeholder_in_template(tmp_path: Path):
    task = _task()
    task["templates"]["t_one/2"] = "place the { object } on the {target}"
    msg = _load_error(_write(tmp_path, [task]))
    assert "task 't_one': template 't_one/2' has a malformed placeholder" in msg


def test_structural_error_names_task_and_key(tmp_path: Path):
    p = _write(tmp_path, [_task("t_zero"), _task(family="juggling", colour="red")])
    msg = _load_error(p)
    assert str(p) in msg
    assert "task 't_one': key 'tasks.1.family'" in msg
    assert "task 't_one': key 'tasks.1.colour': Extra inputs are not permitted" in msg


def test_several_problems_reported_together(tmp_path: Path):
    p = _write(tmp_path, [_task(slots=["object"], modalities={"required": ["sonar"], "optional": []})])
    msg = _load_error(p)
    assert msg.count(f"{p}: task 't_one':") == 4  # 3 templates use 'target', plus the modality


# --- match_template ----------------------------------------------------------------------------


@pytest.mark.parametrize("tid", list(PICK_PLACE_TEMPLATES))
def test_match_each_pick_place_template(pick_place: TaskSpec, tid: str):
    m = match_template(pick_place, PICK_PLACE_TEMPLATES[tid].format(**SLOTS))
    assert m == TemplateMatch(template_id=tid, slots={"object": "red block", "target": "blue coaster"})


def test_match_multi_word_slots(pick_place: TaskSpec):
    m = match_template(pick_place, "move the small dark red wooden block onto the round blue cork coaster")
    assert m == TemplateMatch(
        "pick_place/2", {"object": "small dark red wooden block", "target": "round blue cork coaster"}
    )
    assert match_template(pick_place, "put the cup on the plate") == TemplateMatch(
        "pick_place/1", {"object": "cup", "target": "plate"}
    )


def test_match_case_whitespace_and_trailing_period(pick_place: TaskSpec):
    m = match_template(pick_place, "  Pick Up the Red Block and place it ON THE blue coaster.  ")
    assert m == TemplateMatch("pick_place/0", {"object": "Red Block", "target": "blue coaster"})  # values as written
    m = match_template(pick_place, "put  the red block\ton the blue coaster .")
    assert m == TemplateMatch("pick_place/1", {"object": "red block", "target": "blue coaster"})


def test_match_nothing(pick_place: TaskSpec):
    assert match_template(pick_place, "hand me the red block") is None
    assert match_template(pick_place, "put the red block") is None
    assert match_template(pick_place, "put the on the blue coaster") is None  # a slot needs a word
    # Only one trailing period is dropped; a second one stays part of the last slot value.
    m = match_template(pick_place, "put the red block on the blue coaster..")
    assert m == TemplateMatch("pick_place/1", {"object": "red block", "target": "blue coaster."})


def test_match_prefers_most_literal_characters():
    task = TaskSpec.model_validate(
        _task(
            templates={
                "t_one/0": "put the {object} on {target}",
                "t_one/1": "put the {object} on top of the {target}",
                "t_one/2": "move the {object}",
            }
        )
    )
    # Both t_one/0 (target "top of the blue coaster") and t_one/1 match; t_one/1 is more specific.
    assert match_template(task, "put the red block on top of the blue coaster") == TemplateMatch("t_one/1", SLOTS)
    assert match_template(task, "put the red block on the blue coaster") == TemplateMatch(
        "t_one/0", {"object": "red block", "target": "the blue coaster"}
    )


def test_match_repeated_slot_must_repeat(catalogue: TaskCatalogue):
    task = catalogue.task("stack_three_blocks")
    m = match_template(task, "stack the red cube on the blue cube, then the green cube on the red cube")
    assert m == TemplateMatch(
        "stack_three_blocks/0", {"middle": "red cube", "bottom": "blue cube", "top": "green cube"}
    )
    assert match_template(task, "stack the red cube on the blue cube, then the green cube on the gold cube") is None


def test_match_escapes_regex_characters():
    task = TaskSpec.model_validate(
        _task(
            templates={
                "t_one/0": "put the {object} (carefully) on the {target}?",
                "t_one/1": "move the {object} onto the {target}",
                "t_one/2": "place the {object} on the {target}",
            }
        )
    )
    assert match_template(task, "put the red block (carefully) on the blue coaster?") == TemplateMatch("t_one/0", SLOTS)
    assert match_template(task, "put the red block xcarefullyx on the blue coaster!") is None


# --- check_instruction -------------------------------------------------------------------------


def test_check_good_text_with_metadata_template(pick_place: TaskSpec):
    text = "put the red block on the blue coaster"
    check = check_instruction(pick_place, text, {"template_id": "pick_place/1", "slots": dict(SLOTS)})
    assert check == InstructionCheck(
        ok=True, template_id="pick_place/1", template_source="metadata", slots=SLOTS, problems=[]
    )


def test_check_good_text_without_metadata(pick_place: TaskSpec):
    check = check_instruction(pick_place, "Move the red block onto the blue coaster.", {})
    assert check == InstructionCheck(
        ok=True, template_id="pick_place/2", template_source="matched", slots=SLOTS, problems=[]
    )


def test_check_does_not_modify_text(pick_place: TaskSpec):
    text = "  Put the RED block on the blue coaster.  "
    metadata = {"template_id": "pick_place/1"}
    check = check_instruction(pick_place, text, metadata)
    assert text == "  Put the RED block on the blue coaster.  "
    assert metadata == {"template_id": "pick_place/1"}
    assert check.ok and check.slots == {"object": "RED block", "target": "blue coaster"}


@pytest.mark.parametrize("text", ["", "   ", "\n\t"])
def test_check_empty_text_when_language_needed(pick_place: TaskSpec, text: str):
    check = check_instruction(pick_place, text, {"template_id": "pick_place/1"})
    assert check == InstructionCheck(
        ok=False,
        template_id=None,
        template_source=None,
        slots={},
        problems=["empty instruction, but task 'pick_place_block' needs language; record one from its templates"],
    )


def test_check_empty_text_allowed_without_needs_language(catalogue: TaskCatalogue):
    task = catalogue.task("wipe_surface")
    assert task.needs_language is False
    assert check_instruction(task, "", {}) == InstructionCheck(ok=True, template_id=None, template_source=None)


def test_check_unfilled_placeholder(pick_place: TaskSpec):
    check = check_instruction(pick_place, "put the {object} on the blue coaster", {"slots": dict(SLOTS)})
    assert not check.ok
    assert check.template_id == "pick_place/1" and check.template_source == "matched"
    assert check.slots == {"target": "blue coaster"}  # the placeholder is not a recovered value
    assert check.problems == [
        "unfilled placeholder(s) ['{object}'] in the text; fill them with the episode's slot values"
    ]


def test_check_unfilled_placeholder_with_spaces(pick_place: TaskSpec):
    check = check_instruction(pick_place, "put the red block on the { target }", {"template_id": "pick_place/1"})
    assert not check.ok
    assert check.problems == [
        "unfilled placeholder(s) ['{ target }'] in the text; fill them with the episode's slot values"
    ]
    assert check.slots == {"object": "red block"}


def test_check_metadata_template_of_another_task(pick_place: TaskSpec):
    check = check_instruction(pick_place, "put the red block on the blue coaster", {"template_id": "open_drawer/0"})
    assert not check.ok
    assert check.template_id == "pick_place/1" and check.template_source == "matched"
    assert check.slots == SLOTS
    assert check.problems == [
        "metadata template_id 'open_drawer/0' is not a template of task 'pick_place_block' "
        "(pick_place/0, pick_place/1, pick_place/2, pick_place/3); fix it"
    ]


def test_check_text_not_matching_metadata_template(pick_place: TaskSpec):
    check = check_instruction(pick_place, "move the red block onto the blue coaster", {"template_id": "pick_place/1"})
    assert not check.ok
    assert check.template_id == "pick_place/1" and check.template_source == "metadata"
    assert check.slots == SLOTS  # still what the text says
    assert check.problems == [
        "text does not match metadata template 'pick_place/1' (\"put the {object} on the {target}\") "
        "(it matches 'pick_place/2'); fix the text or the metadata template_id"
    ]


def test_check_metadata_slots_disagree(pick_place: TaskSpec):
    metadata = {"template_id": "pick_place/0", "slots": {"object": "green block", "target": "Blue  Coaster"}}
    check = check_instruction(pick_place, "pick up the red block and place it on the blue coaster", metadata)
    assert not check.ok
    assert check.template_source == "metadata"
    assert check.slots == SLOTS
    # "Blue  Coaster" agrees: case and whitespace are not disagreements.
    assert check.problems == [
        "slot 'object': metadata says 'green block' but the text says 'red block'; fix whichever is wrong"
    ]


def test_check_metadata_slots_not_a_mapping(pick_place: TaskSpec):
    check = check_instruction(pick_place, "put the red block on the blue coaster", {"slots": ["red block"]})
    assert not check.ok
    assert check.problems == ["metadata slots must be a mapping of slot name to value, got list; fix it"]


def test_check_free_form_text_is_ok_but_reported(pick_place: TaskSpec):
    check = check_instruction(pick_place, "grab the red thing and drop it near the coaster", {})
    assert check.ok is True
    assert check.template_id is None and check.template_source is None and check.slots == {}
    assert check.problems == [
        "warning: text matches none of task 'pick_place_block's templates; allowed as free-form, "
        "but record it from a template if it was meant to be one"
    ]
    assert check.warnings == check.problems and check.errors == []


def test_check_free_form_with_metadata_slots_is_not_compared(pick_place: TaskSpec):
    check = check_instruction(pick_place, "tidy up please", {"slots": {"object": "red block"}})
    assert check.ok and len(check.warnings) == 1


# --- draw_template -----------------------------------------------------------------------------


def test_draw_template_deterministic(pick_place: TaskSpec):
    draws = [draw_template(pick_place, f"ep-{i:05d}", seed=7) for i in range(50)]
    assert draws == [draw_template(pick_place, f"ep-{i:05d}", seed=7) for i in range(50)]
    assert all(d in pick_place.templates for d in draws)
    assert draws != [draw_template(pick_place, f"ep-{i:05d}", seed=8) for i in range(50)]


def test_draw_template_pinned_values(pick_place: TaskSpec):
    import hashlib

    digest = hashlib.sha256(b"0:ep-00000").digest()
    expected = list(PICK_PLACE_TEMPLATES)[int.from_bytes(digest[:8], "big") % 4]
    assert draw_template(pick_place, "ep-00000", seed=0) == expected


def test_draw_template_roughly_uniform(pick_place: TaskSpec):
    counts = Counter(draw_template(pick_place, f"station-3/ep-{i:05d}", seed=2026) for i in range(4000))
    assert set(counts) == set(PICK_PLACE_TEMPLATES)
    for tid in PICK_PLACE_TEMPLATES:
        assert abs(counts[tid] / 4000 - 0.25) <= 0.03, (tid, counts[tid])


# --- template_shares ---------------------------------------------------------------------------


def test_template_shares_exact_counts(catalogue: TaskCatalogue):
    assignments = [("pick_place_block", "pick_place/0")] * 2
    assignments += [("pick_place_block", "pick_place/1"), ("pick_place_block", "pick_place/2")]
    assignments += [("open_drawer", "open_drawer/2")] * 3
    shares = template_shares(assignments, catalogue)
    assert list(shares) == ["pick_place_block", "open_drawer"]  # catalogue order, used tasks only
    assert shares["pick_place_block"] == {
        "pick_place/0": {"count": 2, "share": 0.5, "expected": 0.25, "skewed": False},
        "pick_place/1": {"count": 1, "share": 0.25, "expected": 0.25, "skewed": False},
        "pick_place/2": {"count": 1, "share": 0.25, "expected": 0.25, "skewed": False},
        "pick_place/3": {"count": 0, "share": 0.0, "expected": 0.25, "skewed": False},
    }
    # n=4: tolerance 2*sqrt(0.1875/4) = 0.433, so 0.5 (or 0.0) vs 0.25 is not yet a skew.
    assert [row["count"] for row in shares["open_drawer"].values()] == [0, 0, 3]
    assert shares["open_drawer"]["open_drawer/2"]["share"] == 1.0
    assert shares["open_drawer"]["open_drawer/2"]["skewed"] is True  # n=3: tol 2*sqrt((2/9)/3) = 0.544 < 2/3


def test_template_shares_skewed(catalogue: TaskCatalogue):
    counts = {"pick_place/0": 150, "pick_place/1": 100, "pick_place/2": 100, "pick_place/3": 50}
    assignments = [("pick_place_block", tid) for tid, n in counts.items() for _ in range(n)]
    shares = template_shares(assignments, catalogue)["pick_place_block"]
    # n=400: tolerance max(0.1, 2*sqrt(0.1875/400)=0.043) = 0.1
    assert {tid: row["share"] for tid, row in shares.items()} == {
        "pick_place/0": 0.375,
        "pick_place/1": 0.25,
        "pick_place/2": 0.25,
        "pick_place/3": 0.125,
    }
    assert {tid: row["skewed"] for tid, row in shares.items()} == {
        "pick_place/0": True,
        "pick_place/1": False,
        "pick_place/2": False,
        "pick_place/3": True,
    }


def test_template_shares_balanced_not_skewed(catalogue: TaskCatalogue):
    assignments = [("pick_place_block", f"pick_place/{i % 4}") for i in range(400)]
    shares = template_shares(assignments, catalogue)["pick_place_block"]
    assert all(row["count"] == 100 and row["share"] == 0.25 and not row["skewed"] for row in shares.values())


def test_template_shares_rejects_unknown(catalogue: TaskCatalogue):
    with pytest.raises(ValueError, match="'open_drawer/0'"):
        template_shares([("pick_place_block", "open_drawer/0")], catalogue)
    with pytest.raises(ValueError, match="'no_such_task'"):
        template_shares([("no_such_task", "pick_place/0")], catalogue)


# --- modality matrix ---------------------------------------------------------------------------


def test_modality_matrix_rows(catalogue: TaskCatalogue):
    rows = modality_matrix(catalogue)
    assert [r["task_id"] for r in rows] == list(catalogue.ids)
    assert rows[0] == {
        "task_id": "pick_place_block",
        "family": "pick_place",
        "rgb_primary": "required",
        "rgb_wrist": "optional",
        "depth_primary": "optional",
        "joint_positions": "required",
        "joint_velocities": "optional",
        "gripper_width": "required",
        "force_torque": "optional",
    }
    sort_row = next(r for r in rows if r["task_id"] == "sort_by_color")
    assert sort_row["force_torque"] == ""


def test_modality_matrix_markdown(catalogue: TaskCatalogue):
    md = modality_matrix_markdown(catalogue)
    lines = md.splitlines()
    assert lines[0] == (
        "| task | family | rgb_primary | rgb_wrist | depth_primary | joint_positions | joint_velocities "
        "| gripper_width | force_torque |"
    )
    assert lines[1] == "|---|---|---|---|---|---|---|---|---|"
    assert lines[2] == "| pick_place_block | pick_place | R | o | o | R | o | R | o |"
    assert "| sort_by_color | sorting | R | o | o | R | o | R |  |" in lines
    assert "| wipe_surface | contact_rich | R | o | o | R | o | R | R |" in lines
    assert len(lines) == 2 + len(catalogue.tasks) + 2
    assert lines[-1] == "Legend: R = required, o = optional, blank = not recorded for this task."
    assert md.endswith("\n")


def test_task_modalities_check_names_what_is_missing():
    from tasks.task_catalogue import task_modalities_check
    from tasks.vocab import Check, Severity

    task = load_catalogue(CONF_ROOT / "language" / "tasks.yaml").task("scoop_into_container")
    ok = task_modalities_check(task, ["rgb_primary", "rgb_wrist", "joint_positions", "gripper_width", "force_torque"])
    assert ok.passed and ok.value == 0.0 and ok.severity is Severity.REJECT
    bad = task_modalities_check(task, ["rgb_primary", "joint_positions", "gripper_width"])
    assert bad.name is Check.TASK_MODALITIES and not bad.passed and bad.value == 1.0
    assert bad.detail == (
        "task 'scoop_into_container' requires rgb_wrist, which the episode did not record; record it, "
        "or correct the metadata's task_id"
    )
