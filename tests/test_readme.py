import re

from tests.conftest import ROOT


def test_readme_quick_start_matches_ci():
    ci = (ROOT / ".ci" / "run").read_text()
    cmd = re.search(r"^TEST_CMD='(.+)'$", ci, re.M).group(1)
    readme = (ROOT / "README.md").read_text()
    assert cmd in readme
    block = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    commands = [ln for ln in re.findall(r"```(?:bash|sh)?\n(.*?)```", block, re.S)[0].splitlines()
                if ln.strip() and not ln.startswith("#")]
    assert len(commands) == 2 and commands[1] == cmd
    assert "bench run configs/" in commands[0] or "bench compare" in commands[0]


def test_every_config_key_is_documented():
    from bench.config import (
        ConstraintsSection,
        ControllerSection,
        ExperimentSection,
        MetricsSection,
        PlantSection,
        QPSection,
        ReferenceSection,
    )
    from bench.controllers import CONTROLLER_PARAMS
    from bench.plants import PLANTS

    readme = (ROOT / "README.md").read_text()
    sections = {"experiment": ExperimentSection, "plant": PlantSection,
                "reference": ReferenceSection, "qp": QPSection, "controller": ControllerSection,
                "constraints": ConstraintsSection, "metrics": MetricsSection}
    for sec, model in sections.items():
        for key in model.model_fields:
            assert f"`{sec}.{key}`" in readme, f"{sec}.{key} is not in the README"
    from bench.sweep import SWEEP_KEYS

    for key in SWEEP_KEYS:
        assert f"`sweep.{key}`" in readme, f"sweep.{key} is not in the README"
    from dataclasses import fields

    for name, cls in PLANTS.items():
        for f in fields(cls.Params):
            assert f"`plant.params.{f.name}`" in readme
    for name, cls in CONTROLLER_PARAMS.items():
        for f in fields(cls):
            assert f"`controller.{f.name}`" in readme, f"{name}: {f.name}"
