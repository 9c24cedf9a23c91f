"""The nightly deployment in prefect.yaml: its entrypoint, parameters and schedule are valid."""

from __future__ import annotations

import importlib
import importlib.metadata
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def test_prefect_yaml_names_the_build_flow_with_valid_parameters_and_schedule():
    from prefect.client.schemas.schedules import CronSchedule
    from prefect.flows import Flow

    doc = yaml.safe_load((ROOT / "prefect.yaml").read_text())
    (nightly,) = [d for d in doc["deployments"] if d["name"] == "nightly"]
    module, name = nightly["entrypoint"].split(":")
    flow = getattr(importlib.import_module(module.removesuffix(".py").replace("/", ".")), name)
    assert isinstance(flow, Flow) and flow.name == "databuild-build"
    params = flow.validate_parameters(nightly["parameters"])  # raises on an unknown or ill-typed parameter
    assert params["config_path"] == "conf/pipeline.yaml" and (ROOT / params["config_path"]).is_file()
    assert params["raw_root"] is None  # the roots come from conf/pipeline.yaml paths
    (schedule,) = nightly["schedules"]
    cron = CronSchedule(cron=schedule["cron"], timezone=schedule["timezone"])
    assert cron.cron == "0 2 * * *"
    deployment = flow.to_deployment(name="nightly", cron=schedule["cron"], parameters=nightly["parameters"])
    assert deployment.parameters == nightly["parameters"] and deployment.entrypoint.endswith("build_dataset")
    assert doc["prefect-version"] == importlib.metadata.version("prefect")
