"""The task catalogue (``conf/language/tasks.yaml``): tasks, their instruction templates and modalities.

A task owns instruction templates with ``{slot}`` placeholders and the modalities an episode of
it must (``required``) or may (``optional``) record. These functions load and validate the
catalogue, render the task-by-modality matrix for the dataset card, and check that an episode
records what its task requires. Instruction matching and checks live in ``tasks/instructions.py``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, ValidationError

from tasks.config import ConfigError, load_yaml
from tasks.modality_spec import load_modality_spec
from tasks.paths import CONF_ROOT
from tasks.validate_timing import CheckResult
from tasks.vocab import Check, Severity


@lru_cache(maxsize=1)
def project_modalities() -> tuple[str, ...]:
    """The modality names a task may use by default: the project's spec (``conf/modalities.yaml``), in its order."""
    return load_modality_spec(CONF_ROOT / "modalities.yaml").names


TaskFamily = Literal["pick_place", "sorting", "tool_use", "articulated", "contact_rich", "multi_step"]
SnakeName = Annotated[str, StringConstraints(pattern=r"^[a-z][a-z0-9_]*$")]
TemplateId = Annotated[str, StringConstraints(pattern=r"^[a-z][a-z0-9_]*/[0-9]+$")]

#: A well-formed placeholder in a template: ``{slot}``.
SLOT_PATTERN = re.compile(r"\{([a-z][a-z0-9_]*)\}")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ModalityUse(_Strict):
    """Which modalities an episode of a task must record and which it may record."""

    required: tuple[str, ...] = Field(description="an episode of the task without one of these is unusable")
    optional: tuple[str, ...] = Field((), description="recorded when the station has the sensor")


class TaskSpec(_Strict):
    """One task of the catalogue: its family, slots, instruction templates and modalities."""

    id: SnakeName = Field(description="snake_case task id")
    family: TaskFamily = Field(description="task family")
    needs_language: bool = Field(description="an episode of this task must carry an instruction")
    slots: tuple[SnakeName, ...] = Field(description="slot names the templates may use")
    templates: dict[TemplateId, str] = Field(description="template id -> sentence with {slot} placeholders")
    modalities: ModalityUse


class TaskCatalogue(_Strict):
    """All tasks, in file order."""

    version: int = 1
    tasks: tuple[TaskSpec, ...]

    @property
    def ids(self) -> tuple[str, ...]:
        """Task ids in catalogue order."""
        return tuple(t.id for t in self.tasks)

    def task(self, task_id: str) -> TaskSpec:
        """The task with this id.

        Args:
            task_id: A task id of the catalogue.

        Returns:
            The task.

        Raises:
            KeyError: When no task has this id.
        """
        for t in self.tasks:
            if t.id == task_id:
                return t
        raise KeyError(f"unknown task id {task_id!r}; known: {', '.join(self.ids)}")


# --- loading ---------------------------------------------------------------------------------


def template_slots(template: str) -> list[str]:
    """Slot names a template uses, in order of appearance (repeats included).

    Args:
        template: A template sentence such as ``"put the {object} on the {target}"``.

    Returns:
        The placeholder names, e.g. ``["object", "target"]``.
    """
    return SLOT_PATTERN.findall(template)


def _task_problems(task: TaskSpec, allowed: frozenset[str]) -> list[str]:
    """Everything wrong with one task on its own (slots, template count, modalities)."""
    problems = []
    if len(task.templates) < 3:
        problems.append(f"has {len(task.templates)} template(s), needs at least 3; add templates")
    for tid, text in task.templates.items():
        unknown = sorted(set(template_slots(text)) - set(task.slots))
        if unknown:
            problems.append(f"template '{tid}' uses slot(s) {unknown} not in slots {list(task.slots)}; declare them")
        if set("{}") & set(SLOT_PATTERN.sub("", text)):
            problems.append(f"template '{tid}' has a malformed placeholder; write slots as {{name}}")
    use = task.modalities
    for name in sorted(set(use.required + use.optional) - allowed):
        problems.append(f"unknown modality '{name}'; use one of {sorted(allowed)}")
    for name in sorted(set(use.required) & set(use.optional)):
        problems.append(f"modality '{name}' is both required and optional; keep it in one list")
    return problems


def catalogue_problems(catalogue: TaskCatalogue, allowed: Iterable[str] | None = None) -> list[tuple[str, str]]:
    """Semantic problems of a structurally valid catalogue.

    Args:
        catalogue: The parsed catalogue.
        allowed: Modality names a task may use (default: the project's spec).

    Returns:
        ``(task_id, problem)`` pairs, empty when the catalogue is usable.
    """
    allowed = frozenset(project_modalities() if allowed is None else allowed)
    problems: list[tuple[str, str]] = []
    seen_tasks: set[str] = set()
    template_owner: dict[str, str] = {}
    for task in catalogue.tasks:
        if task.id in seen_tasks:
            problems.append((task.id, "duplicate task id; task ids must be unique, rename one"))
        seen_tasks.add(task.id)
        for tid in task.templates:
            owner = template_owner.setdefault(tid, task.id)
            if owner != task.id:
                problems.append((task.id, f"template id '{tid}' is already used by task '{owner}'; rename it"))
        problems.extend((task.id, p) for p in _task_problems(task, allowed))
    return problems


def _task_label(data: Any, loc: tuple[Any, ...]) -> str:
    """``task 'id'`` for a pydantic error located inside ``tasks[i]``, else ``""``."""
    if len(loc) >= 2 and loc[0] == "tasks" and isinstance(loc[1], int) and isinstance(data, dict):
        tasks = data.get("tasks")
        if isinstance(tasks, list) and loc[1] < len(tasks) and isinstance(tasks[loc[1]], dict):
            return f"task '{tasks[loc[1]].get('id', f'#{loc[1]}')}': "
        return f"task #{loc[1]}: "
    return ""


def _format_errors(path: Path, data: Any, err: ValidationError) -> str:
    """One line per pydantic error, naming the file, the task id and the key."""
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"])
        label = _task_label(data, e["loc"])
        lines.append(f"{path}: {label}key '{key}': {e['msg']} (got {e.get('input')!r}); fix it in {path.name}")
    return "; ".join(lines)


def load_catalogue(path: Path | str, allowed_modalities: Iterable[str] | None = None) -> TaskCatalogue:
    """Load and validate a task catalogue YAML file.

    Args:
        path: The catalogue file, e.g. ``CONF_ROOT / "language" / "tasks.yaml"``.
        allowed_modalities: Modality names tasks may require or record optionally (default: the project's spec).

    Returns:
        The validated catalogue.

    Raises:
        ConfigError: (a ``ValueError``) naming the file, the task id and the problem, for a bad
            structure, duplicate task or template ids, undeclared slots, fewer than 3 templates,
            unknown modalities or a modality both required and optional.
    """
    path = Path(path)
    data = load_yaml(path)
    try:
        catalogue = TaskCatalogue.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_errors(path, data, exc)) from exc
    problems = catalogue_problems(catalogue, allowed_modalities)
    if problems:
        raise ConfigError("; ".join(f"{path}: task '{tid}': {p} (in {path.name})" for tid, p in problems))
    return catalogue


# --- dataset card ----------------------------------------------------------------------------


def modality_matrix(catalogue: TaskCatalogue, modalities: Iterable[str] | None = None) -> list[dict[str, str]]:
    """One row per task: its id, family and whether each modality is required, optional or unused.

    Args:
        catalogue: The task catalogue.
        modalities: The modality columns, in order (default: the project's spec).

    Returns:
        Rows like ``{"task_id": ..., "family": ..., "rgb_primary": "required", "rgb_wrist": "", ...}``.
    """
    modalities = project_modalities() if modalities is None else tuple(modalities)
    rows = []
    for task in catalogue.tasks:
        row = {"task_id": task.id, "family": task.family}
        for name in modalities:
            use = task.modalities
            row[name] = "required" if name in use.required else "optional" if name in use.optional else ""
        rows.append(row)
    return rows


def modality_matrix_markdown(catalogue: TaskCatalogue, modalities: Iterable[str] | None = None) -> str:
    """The task-by-modality matrix as a Markdown table for the dataset card.

    Args:
        catalogue: The task catalogue.
        modalities: The modality columns, in order (default: the project's spec).

    Returns:
        A table (task, family, one column per modality; ``R`` required, ``o`` optional, blank
        unused) followed by a legend line, newline-terminated.
    """
    modalities = project_modalities() if modalities is None else tuple(modalities)
    cell = {"required": "R", "optional": "o", "": ""}
    lines = [
        "| " + " | ".join(("task", "family", *modalities)) + " |",
        "|" + "---|" * (2 + len(modalities)),
    ]
    for row in modality_matrix(catalogue, modalities):
        cells = [row["task_id"], row["family"], *(cell[row[m]] for m in modalities)]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Legend: R = required, o = optional, blank = not recorded for this task."]
    return "\n".join(lines) + "\n"


def task_modalities_check(task: TaskSpec, present: Iterable[str]) -> CheckResult:
    """Whether the episode records every modality its task requires (REJECT: the task cannot be learned without).

    Args:
        task: The episode's task.
        present: The modality (stream) names the episode has.

    Returns:
        The result: value = number of required modalities missing, threshold 0.
    """
    have = set(present)
    missing = [m for m in task.modalities.required if m not in have]
    if not missing:
        detail = f"task '{task.id}' requires {', '.join(task.modalities.required)}: all recorded"
        return CheckResult(Check.TASK_MODALITIES, True, 0.0, 0.0, Severity.REJECT, detail)
    detail = (
        f"task '{task.id}' requires {', '.join(missing)}, which the episode did not record; record "
        f"{'it' if len(missing) == 1 else 'them'}, or correct the metadata's task_id"
    )
    return CheckResult(Check.TASK_MODALITIES, False, float(len(missing)), 0.0, Severity.REJECT, detail)
