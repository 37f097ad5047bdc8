"""Parity with the official ST-P3 network (OpenDriveLab/ST-P3), run separately as the independent truth.

The reference is built and run by tests/reference/run_reference.py in a subprocess (its package is also called
``stp3``) at small sizes with random weights; here its state dict is mapped onto ours (stp3.compat.mapping) under
``--config paper-reference`` with the same sizes and every output compared. Needs STP3_REFERENCE_REPO (a checkout
of OpenDriveLab/ST-P3) and, for its dependencies (efficientnet_pytorch, timm, fvcore, scikit-image),
STP3_REFERENCE_DEPS (os.pathsep-separated paths put before it on PYTHONPATH).

The truth is the reference run in float64 after its image encoder (the "mixed64" run; its weights are float32
values; its encoder stays float32, where float32 and float64 agree to 2e-6 and float64 convolutions are slow): as
built, in float32, its outputs are up to ~3e-4 (relative) off that value, mostly from its float32 cumulative-sum
BEV pooling (1e-5 there) amplified by the random network; ours, in float32, stays within 1e-4 of it. Our point geometry is float64 in
this test (lift.geometry_dtype=float64): two float32 computations in different orders can put the odd point on
the other side of a cell boundary.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from stp3.compat.mapping import ours_to_reference, reference_table, reference_to_ours
from stp3.config import DECODER_HEADS, load_config
from stp3.models import STP3
from stp3.models.encoder import Encoder

REPO = os.environ.get("STP3_REFERENCE_REPO", "")
pytestmark = pytest.mark.skipif(
    not REPO or not Path(REPO, "stp3", "models", "stp3.py").is_file(),
    reason="needs a checkout of OpenDriveLab/ST-P3: set STP3_REFERENCE_REPO (and STP3_REFERENCE_DEPS for its "
    "dependencies); the official network runs in a subprocess",
)

TOL = 1e-4  # max |ours - reference| / max |reference|, float32, eval mode
BASE = {
    "x_bound": [-20.0, 20.0, 1.0],
    "y_bound": [-16.0, 16.0, 1.0],
    "z_bound": [-10.0, 10.0, 20.0],
    "d_bound": [2.0, 26.0, 2.0],
    "receptive_field": 3,
    "encoder": "efficientnet-b4",
    "out_channels": 64,
    "latent_dim": 32,
    "runs": ["float32", "mixed64"],
}
CASES = {
    # 2 samples, 3 frames, 6 cameras, 4 future frames, the planner's tensors too (40 x 32 grid: odd sizes in the
    # distribution's strided blocks); gru_state: what planning.gru_hidden must be for the image size
    "prediction": {
        **BASE,
        "final_dim": [32, 64],
        "n_future": 4,
        "method": "GAUSSIAN",
        "planning": True,
        "gru_state": 8,
        "batch": 2,
        "seed": 0,
    },
    "perception": {
        **BASE,
        "final_dim": [32, 64],
        "n_future": 0,
        "method": "GAUSSIAN",
        "planning": False,
        "gru_state": 8,
        "batch": 1,
        "seed": 1,
    },
    "bernoulli": {
        **BASE,
        "final_dim": [32, 64],
        "n_future": 2,
        "method": "BERNOULLI",
        "planning": False,
        "gru_state": 8,
        "batch": 1,
        "seed": 2,
    },
}
HEADS = tuple(DECODER_HEADS)  # every decoder head, the cost volume included


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """{case: the reference's saved result} (one subprocess for all cases)."""
    out = tmp_path_factory.mktemp("reference") / "results.pt"
    paths = [p for p in os.environ.get("STP3_REFERENCE_DEPS", "").split(os.pathsep) if p] + [REPO]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(paths))
    script = Path(__file__).parent / "reference" / "run_reference.py"
    proc = subprocess.run(
        [
            sys.executable,
            "-W",
            "ignore",
            str(script),
            "--spec",
            json.dumps(list(CASES.values())),
            "--out",
            str(out),
        ],
        env=env,
        cwd=str(out.parent),
        capture_output=True,
        text=True,
    )
    if proc.returncode:
        pytest.fail(f"the reference run failed:\n{proc.stderr[-3000:]}")
    return dict(zip(CASES, torch.load(out, weights_only=True)))


def stage_of(spec: dict) -> str:
    return "planning" if spec["planning"] else ("prediction" if spec["n_future"] else "perception")


def our_config(spec: dict, extra=()):
    ov = [
        f"image.final_dim={spec['final_dim']}",
        f"bev.x_bound={spec['x_bound']}",
        f"bev.y_bound={spec['y_bound']}",
        f"bev.z_bound={spec['z_bound']}",
        f"lift.d_bound={spec['d_bound']}",
        f"time.receptive_field={spec['receptive_field']}",
        f"time.n_future={spec['n_future']}",
        f"planning.horizon={max(spec['n_future'], 1)}",
        f"planning.gru_hidden={spec.get('gru_state', 256)}",
        "model.encoder.pretrained=false",
        f"model.encoder.out_channels={spec['out_channels']}",
        f"model.distribution.latent_dim={spec['latent_dim']}",
        f"model.distribution.kind={spec['method'].lower()}",
        "lift.geometry_dtype=float64",
        *extra,
    ]
    if not spec["planning"]:  # the reference builds its cost-volume head with the planner only
        ov.append("model.decoder.heads=[" + ",".join(h for h in HEADS if h != "costvolume") + "]")
    return load_config("paper-reference", ov)


def run_ours(result: dict, extra=(), stage: str | None = None):
    """Our network with the reference's weights on its batch -> (outputs, front-camera features)."""
    spec = result["spec"]
    cfg = our_config(spec, extra)
    stage = stage or ("prediction" if spec["n_future"] else "perception")
    ref_state = {k: v for k, v in result["state_dict"].items() if not k.startswith("planning.")}
    model = STP3(cfg, stage)
    model.load_state_dict(reference_to_ours(ref_state, cfg, stage), strict=stage != "perception")
    model.eval()
    inp = result["inputs"]
    feats = {}
    model.encoder.register_forward_hook(lambda m, i, o: feats.update(f=o[0]))
    with torch.no_grad():
        out = model(
            {
                "image": inp["image"],
                "intrinsics": inp["intrinsics"],
                "extrinsics": inp["extrinsics"],
                "future_egomotion": inp["egomotion_matrix"],
            }
        )
    B, R, N = inp["image"].shape[:3]
    out["cam_front"] = feats["f"].view(B, R, N, *feats["f"].shape[1:])[
        :, -1, cfg.image.cameras.index("CAM_FRONT")
    ]
    return out, cfg


def rel(ours: torch.Tensor, ref: torch.Tensor) -> float:
    assert tuple(ours.shape) == tuple(ref.shape), (tuple(ours.shape), tuple(ref.shape))
    return float((ours.float() - ref.float()).abs().max() / ref.float().abs().max().clamp_min(1e-12))


def reference_outputs(result: dict, run: str = "mixed64") -> dict:
    """The reference's outputs of ``run`` under our names."""
    spec, out, inter = result["spec"], result[f"outputs_{run}"], result[f"intermediate_{run}"]
    ref = {k: out[k] for k in HEADS if k in out}
    ref["depth"] = out["depth_prediction"]
    if spec["planning"]:  # the front camera's present features, the planner's input (none without a planner)
        ref["cam_front"] = out["cam_front"]
    L = spec["latent_dim"]
    if spec["n_future"] and spec["method"] == "GAUSSIAN":
        mls = inter["present_distribution"][:, 0]
        ref["present_mu"], ref["present_log_sigma"] = mls[:, :L], mls[:, L : 2 * L].clamp(-5.0, 5.0)
    elif spec["n_future"]:
        ref["present_log_prob"] = inter["present_distribution"]
    return ref


@pytest.mark.parametrize("case", list(CASES))
def test_every_output_matches_the_reference(reference, case):
    result = reference[case]
    ours, _ = run_ours(result)
    ref = reference_outputs(result)
    # the heads, depth, front-camera features and the present distribution: nothing left uncompared
    spec = result["spec"]
    expected = (set(HEADS) if spec["planning"] else set(HEADS) - {"costvolume"}) | {"depth"}
    expected |= {"cam_front"} if spec["planning"] else set()
    if result["spec"]["n_future"]:
        expected |= {"present_mu", "present_log_sigma"} if case != "bernoulli" else {"present_log_prob"}
    assert set(ref) == expected
    diffs = {k: rel(ours[k], ref[k]) for k in ref}
    assert max(diffs.values()) <= TOL, {k: f"{v:.2e}" for k, v in diffs.items()}
    # not a comparison of constants: the outputs vary over the grid
    assert float(ref["segmentation"].std()) > 0.1 * float(ref["segmentation"].abs().max())
    # the reference as it runs (float32): ours is no farther from it than its own float32 rounding takes it
    ref32 = reference_outputs(result, "float32")
    for k in ref32:
        assert rel(ours[k], ref32[k]) <= rel(ref32[k], ref[k]) + TOL, k


# controls that the comparison above can fail: a reference option switched back to ours leaves the tolerance
# (the truncation bug, the trunk's padding, the accumulation; the others are unit-tested against hand values)
@pytest.mark.parametrize(
    "override",
    ["lift.cell_index=floor", "model.encoder.padding=symmetric", "model.temporal.accumulation=paper"],
)
def test_switching_a_reference_option_back_breaks_parity(reference, override):
    result = reference["perception"]
    ours, _ = run_ours(result, [override])
    ref = reference_outputs(result)
    diffs = {k: rel(ours[k], ref[k]) for k in ("segmentation", "hdmap", "depth")}
    assert max(diffs.values()) > 10 * TOL, diffs


@pytest.mark.parametrize("case", list(CASES))
def test_mapping_both_ways_covers_every_tensor(reference, case):
    # reference -> ours leaves no reference tensor unmapped and no tensor of ours unset (it raises otherwise);
    # ours -> reference gives back every reference tensor, bit for bit, constants included
    result = reference[case]
    spec = result["spec"]
    stage = stage_of(spec)
    cfg = our_config(spec)
    ref_state = result["state_dict"]
    ours = reference_to_ours(ref_state, cfg, stage)
    model = STP3(cfg, stage)
    missing, unexpected = model.load_state_dict(ours, strict=False)
    assert unexpected == []
    unused = ("distribution.", "predictor.", "prediction_tail.") if stage == "perception" else ()
    assert [k for k in missing if not k.startswith(unused)] == []
    back = ours_to_reference(ours if stage != "perception" else model.state_dict(), cfg, stage)
    assert set(back) == set(ref_state)
    for k, v in ref_state.items():
        assert back[k].dtype == v.dtype or k == "bev_dimension", k
        assert torch.equal(back[k].to(v.dtype), v), k
    assert len(reference_table(cfg, stage)) == len(ours)


def test_efficientnet_pytorch_weight_file_loads_as_the_mapping_does(reference, tmp_path):
    # model.encoder.weights with efficientnet_pytorch's names (the reference's trunk, its ImageNet file format)
    result = reference["perception"]
    cfg = our_config(result["spec"])
    prefix = "encoder.backbone."
    trunk = {k[len(prefix) :]: v for k, v in result["state_dict"].items() if k.startswith(prefix)}
    path = tmp_path / "efficientnet-b4.pth"
    torch.save(trunk, path)
    cfg_w = copy.deepcopy(cfg)
    cfg_w.model.encoder.pretrained, cfg_w.model.encoder.weights = True, str(path)
    enc = Encoder(cfg_w)
    mapped = reference_to_ours(result["state_dict"], cfg, "perception")
    got = enc.state_dict()
    names = [k for k in mapped if k.startswith(("encoder.stem.", "encoder.deep."))]
    assert len(names) == len(trunk)
    for k in names:
        assert torch.equal(got[k[len("encoder.") :]], mapped[k]), k
