"""Import boundaries of docs/design.md's module map, checked in fresh interpreters (sys.modules after an import)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def loaded_after(*modules: str) -> set[str]:
    """Names in sys.modules after importing ``modules`` in a new interpreter run from this checkout."""
    code = (
        "import json, sys\n"
        + "".join(f"import {m}\n" for m in modules)
        + "print(json.dumps(sorted(sys.modules)))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )
    assert out.returncode == 0, out.stderr
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def test_evaluation_and_inference_import_none_of_the_training_loop():
    mods = loaded_after("stp3.evaluation", "stp3.inference")
    assert "stp3.evaluation" in mods and "stp3.checkpoint" in mods  # the probe itself works
    assert "stp3.training" not in mods


def test_network_needs_neither_the_dataset_nor_hdf5():
    mods = loaded_after("stp3.models.stp3")
    assert "stp3.data.images" in mods
    assert "stp3.data.dataset" not in mods and "h5py" not in mods


def test_preprocess_does_not_import_the_dataset():
    mods = loaded_after("data_tools.preprocess")
    assert "stp3.data.images" in mods and "stp3.data.depth_bins" in mods
    assert "stp3.data.dataset" not in mods and "stp3.training" not in mods


@pytest.mark.parametrize("module", ["stp3.stages", "stp3cli.main", "stp3cli.train"])
def test_cli_and_stage_registry_start_without_torch(module):
    assert "torch" not in loaded_after(module)


def test_config_imports_neither_the_stage_registry_nor_torch():
    """The config validates its per-stage settings against stp3.stage_names, a leaf, not the registry."""
    mods = loaded_after("stp3.config")
    assert "stp3.config.schema" in mods and "stp3.stage_names" in mods
    assert "stp3.stages" not in mods and "stp3.builders" not in mods and "torch" not in mods


def test_stage_registry_imports_no_model_or_loss():
    mods = loaded_after("stp3.stages")
    assert not {m for m in mods if m.startswith("stp3.models") or m in ("stp3.losses", "stp3.builders")}


def test_models_and_losses_take_the_stages_from_the_registry_not_the_builders():
    mods = loaded_after("stp3.models.stp3", "stp3.losses")
    assert "stp3.stages" in mods and "stp3.builders" not in mods


def test_seeding_and_distributed_import_nothing_of_the_project_above_them():
    """stp3.seeding is a leaf; stp3.distributed takes only the errors; the checkpoint format holds no RNG code."""
    assert {m for m in loaded_after("stp3.seeding") if m.startswith("stp3")} == {"stp3", "stp3.seeding"}
    assert {m for m in loaded_after("stp3.distributed") if m.startswith("stp3")} == {
        "stp3",
        "stp3.distributed",
        "stp3.errors",
    }
    assert "stp3.seeding" not in loaded_after("stp3.checkpoint")
    assert {"stp3.seeding", "stp3.distributed"} <= loaded_after("stp3.training")


def test_synthetic_world_imports_neither_the_scenarios_nor_the_scene_assembly():
    """world.py is the static town; scenes.py assembles scenes from it and from scenarios.py, never the reverse."""
    mods = loaded_after("data_tools.synthetic.world")
    assert "data_tools.synthetic.world" in mods
    assert "data_tools.synthetic.scenarios" not in mods and "data_tools.synthetic.scenes" not in mods
    assert {"data_tools.synthetic.scenarios", "data_tools.synthetic.world"} <= loaded_after(
        "data_tools.synthetic.scenes"
    )
