"""Drive the official ST-P3 network (OpenDriveLab/ST-P3) on a small random case and save what it computes.

Our own driver code, run in its own process with ``PYTHONPATH=<refdeps>:<ST-P3 checkout>`` (the reference's
package is also called ``stp3``: it must never share a process with ours). It

1. builds the reference ``stp3.models.stp3.STP3`` from its own config (``stp3/config.py``) with the sizes of a
   JSON spec, random weights (efficientnet_pytorch's ``from_pretrained`` is replaced by ``from_name``: no
   download; BN / LayerNorm affine parameters and ConvNeXt layer scales are drawn at random so that no block is an
   identity by its init, and the BN running statistics are those of the batch itself, so that activations keep
   their scale through the network),
2. draws a batch: uint8 images (normalised as its dataset does), a 6-camera rig with per-frame jitter, and 6-DoF
   egomotion vectors with turns (plus the 4x4 matrices its ``pose_vec2mat`` makes of them, for our side),
3. runs it in eval mode: "float32" as built; "geometry64": the network in float32, the points' geometry in
   float64 (float32 rounding in a different order moves the odd point across a cell boundary, so the cells are
   only comparable when both sides compute them precisely); "float64": all of it converted to float64 (the
   precise value of the same function; its float32 cumulative-sum pooling alone is ~1e-5 relative off);
   "mixed64": the image encoder in float32 (float64 convolutions are slow on a CPU), the rest in float64,
4. saves ``{spec, state_dict, inputs, outputs_<run>, intermediate_<run>}`` (tensors and plain containers only)
   with ``torch.save``.

Usage: ``python run_reference.py --spec '{...}' --out FILE`` (or a JSON list of specs: one process, one file
holding the list of results); spec keys: final_dim, x_bound, y_bound, z_bound,
d_bound, receptive_field, n_future, encoder ('efficientnet-b4'), out_channels, latent_dim, method ('GAUSSIAN' |
'BERNOULLI'), planning (bool: builds the cost-volume head and the planner), gru_state (its PLANNING.GRU_STATE_SIZE),
batch, seed, runs (a subset of ["float32", "geometry64", "float64"], all by default).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import torch
from torch import nn


def build_config(spec: dict):
    from stp3.config import get_cfg

    cfg = get_cfg()
    cfg.IMAGE.FINAL_DIM = tuple(spec["final_dim"])
    cfg.LIFT.X_BOUND, cfg.LIFT.Y_BOUND = list(spec["x_bound"]), list(spec["y_bound"])
    cfg.LIFT.Z_BOUND, cfg.LIFT.D_BOUND = list(spec["z_bound"]), list(spec["d_bound"])
    cfg.TIME_RECEPTIVE_FIELD = spec["receptive_field"]
    cfg.N_FUTURE_FRAMES = spec["n_future"]
    cfg.MODEL.ENCODER.NAME = spec["encoder"]
    cfg.MODEL.ENCODER.OUT_CHANNELS = spec["out_channels"]
    cfg.MODEL.DISTRIBUTION.LATENT_DIM = spec["latent_dim"]
    cfg.MODEL.BN_MOMENTUM = 0.05
    cfg.PROBABILISTIC.ENABLED = spec["n_future"] > 0
    cfg.PROBABILISTIC.METHOD = spec["method"]
    cfg.SEMANTIC_SEG.PEDESTRIAN.ENABLED = True
    cfg.SEMANTIC_SEG.HDMAP.ENABLED = True
    cfg.INSTANCE_SEG.ENABLED = True
    cfg.INSTANCE_FLOW.ENABLED = True
    cfg.PLANNING.ENABLED = bool(spec["planning"])
    cfg.PLANNING.GRU_STATE_SIZE = spec.get("gru_state", 256)
    return cfg


def randomize(model: nn.Module, gen: torch.Generator) -> None:
    """Draw normalisation parameters / statistics and layer scales so that no block starts as an identity."""
    from stp3.layers.convolutions import Block, LayerNorm

    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)):
                n = m.num_features
                m.weight.copy_(0.5 + torch.rand(n, generator=gen))
                m.bias.copy_(0.1 * torch.randn(n, generator=gen))
                m.running_mean.copy_(0.1 * torch.randn(n, generator=gen))
                m.running_var.copy_(0.5 + torch.rand(n, generator=gen))
                m.num_batches_tracked.fill_(int(torch.randint(1, 1000, (1,), generator=gen)))
            elif isinstance(m, (LayerNorm, nn.LayerNorm)):
                m.weight.copy_(0.5 + torch.rand(m.weight.shape, generator=gen))
                m.bias.copy_(0.1 * torch.randn(m.bias.shape, generator=gen))
            if isinstance(m, Block) and m.gamma is not None:
                m.gamma.copy_(0.5 + 0.5 * torch.rand(m.gamma.shape, generator=gen))


def calibrate_batchnorm(model: nn.Module, inputs: dict) -> None:
    """Running statistics of every BN := the statistics of its input on this batch (one training-mode pass), so
    that random weights keep unit-scale activations through the whole network (with drawn statistics the
    signal fades in the deep trunk and the outputs barely depend on the images)."""
    bns = [m for m in model.modules() if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d))]
    momentum = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average: exactly this batch's statistics
    model.train()
    with torch.no_grad():
        model(inputs["image_norm"], inputs["intrinsics"], inputs["extrinsics"], inputs["egomotion_vec"])
    for m, mom in zip(bns, momentum):
        m.momentum = mom
    model.eval()


def make_inputs(spec: dict, n_cams: int, gen: torch.Generator) -> dict:
    from stp3.utils.geometry import pose_vec2mat

    B, R, F = spec["batch"], spec["receptive_field"], spec["n_future"]
    S = R + max(F, 0)
    H, W = spec["final_dim"]
    image = torch.randint(0, 256, (B, R, n_cams, 3, H, W), generator=gen, dtype=torch.uint8)
    # the reference dataset: ToTensor (/255) then Normalize(ImageNet mean, std)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)
    image_norm = (image.float() / 255.0 - mean) / std

    yaws = [55.0, 0.0, -55.0, 110.0, 180.0, -110.0][:n_cams]  # CAM_FRONT_LEFT .. CAM_BACK_RIGHT
    cam_to_ego = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    ext = torch.zeros(B, R, n_cams, 4, 4)
    intr = torch.zeros(B, R, n_cams, 3, 3)
    for b in range(B):
        for t in range(R):
            for n, yaw in enumerate(yaws):
                yaw_r = math.radians(yaw) + 0.02 * float(torch.randn(1, generator=gen))
                pitch = 0.05 * float(torch.randn(1, generator=gen))  # about the camera's x axis (down/up)
                c, s = math.cos(yaw_r), math.sin(yaw_r)
                rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
                cp, sp = math.cos(pitch), math.sin(pitch)
                rx = torch.tensor([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
                ext[b, t, n, :3, :3] = rz @ cam_to_ego @ rx
                ext[b, t, n, :3, 3] = torch.tensor([1.0 * c, 0.5 * s, 1.6]) + 0.05 * torch.randn(
                    3, generator=gen
                )
                ext[b, t, n, 3, 3] = 1.0
                f = 0.5 * W / math.tan(math.radians(35)) * (1 + 0.05 * float(torch.randn(1, generator=gen)))
                intr[b, t, n] = torch.tensor(
                    [
                        [f, 0.0, W / 2 - 0.5 + float(torch.randn(1, generator=gen))],
                        [0.0, f, H / 2 - 0.5 + float(torch.randn(1, generator=gen))],
                        [0.0, 0.0, 1.0],
                    ]
                )
    # frame t -> t+1: the world moves back 1-3 m, sideways, and turns by up to ~0.3 rad; small roll / pitch
    vec = torch.zeros(B, S, 6)
    vec[..., 0] = -1.0 - 2.0 * torch.rand(B, S, generator=gen)
    vec[..., 1] = 0.5 * torch.randn(B, S, generator=gen)
    vec[..., 2] = 0.05 * torch.randn(B, S, generator=gen)
    vec[..., 3:5] = 0.02 * torch.randn(B, S, 2, generator=gen)
    vec[..., 5] = 0.3 * (2 * torch.rand(B, S, generator=gen) - 1)
    return {
        "image": image,
        "image_norm": image_norm,
        "intrinsics": intr,
        "extrinsics": ext,
        "egomotion_vec": vec,
        "egomotion_matrix": pose_vec2mat(vec.double()),
    }


def run(model: nn.Module, inputs: dict, dtype: torch.dtype, geometry64: bool = False) -> tuple[dict, dict]:
    """One eval forward in ``dtype``; returns (outputs, intermediate tensors caught by hooks). ``geometry64``:
    the points' geometry (frustum -> ego frame -> present frame -> cell) in float64, the network in ``dtype``."""
    inter: dict = {}

    def keep(name):
        def hook(_m, _inp, out):
            inter[name] = out

        return hook

    handles = [
        model.encoder.register_forward_hook(keep("encoder")),
        model.temporal_model.register_forward_hook(keep("temporal")),
    ]
    if hasattr(model, "present_distribution"):
        handles.append(model.present_distribution.register_forward_hook(keep("present_distribution")))
    if hasattr(model, "future_prediction"):
        handles.append(model.future_prediction.register_forward_hook(keep("future_prediction")))
        handles.append(model.future_prediction.dual_grus.register_forward_hook(keep("dual_gru")))
    projection = model.projection_to_birds_eye_view
    get_geometry = model.get_geometry

    def projection_kept(x, geometry, future_egomotion):
        out = projection(x, geometry, future_egomotion.double() if geometry64 else future_egomotion)
        inter["bev"] = out
        return out

    def geometry_double(intrinsics, extrinsics):
        frustum = model.frustum.data
        model.frustum.data = frustum.double()
        try:
            return get_geometry(intrinsics.double(), extrinsics.double())
        finally:
            model.frustum.data = frustum

    model.projection_to_birds_eye_view = projection_kept
    if geometry64:
        model.get_geometry = geometry_double
    default = torch.get_default_dtype()
    torch.set_default_dtype(dtype)  # the reference allocates its BEV buffers in the default dtype
    try:
        with torch.no_grad():
            out = model(
                inputs["image_norm"].to(dtype),
                inputs["intrinsics"].to(dtype),
                inputs["extrinsics"].to(dtype),
                inputs["egomotion_vec"].to(dtype),
            )
    finally:
        torch.set_default_dtype(default)
        model.projection_to_birds_eye_view = projection
        model.get_geometry = get_geometry
        for h in handles:
            h.remove()
    feat, depth = inter.pop("encoder")
    inter["encoder_feature"], inter["encoder_depth"] = feat, depth
    outputs = {k: v.float() for k, v in out.items() if torch.is_tensor(v)}
    return outputs, {k: v.float() for k, v in inter.items() if torch.is_tensor(v)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", required=True, help="JSON object (see the module docstring) or a list of them")
    ap.add_argument("--out", required=True, help="file: one result, or a list of results for a list of specs")
    args = ap.parse_args(argv)
    specs = json.loads(args.spec)

    import efficientnet_pytorch
    import numpy as np

    if not hasattr(np, "int"):  # the reference uses NumPy's alias removed in 1.24; it meant the builtin
        np.int = int

    # random weights, no download: from_pretrained = from_name + a weight file, the same padding (native size)
    efficientnet_pytorch.EfficientNet.from_pretrained = classmethod(
        lambda cls, name, **kw: cls.from_name(name)
    )
    results = [run_case(s) for s in (specs if isinstance(specs, list) else [specs])]
    torch.save(results if isinstance(specs, list) else results[0], args.out)
    return 0


def run_case(spec: dict) -> dict:
    """Build, randomise and run the reference for one spec -> the saved result dict."""
    from stp3.models.stp3 import STP3 as ReferenceSTP3

    torch.manual_seed(spec["seed"])
    cfg = build_config(spec)
    model = ReferenceSTP3(cfg)
    gen = torch.Generator().manual_seed(spec["seed"] + 1)
    randomize(model, gen)
    inputs = make_inputs(spec, len(cfg.IMAGE.NAMES), gen)
    calibrate_batchnorm(model, inputs)
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    result = {"spec": spec, "state_dict": state, "inputs": inputs}
    runs = spec.get("runs", ["float32", "geometry64", "mixed64", "float64"])
    for name in (
        "float32",
        "geometry64",
        "mixed64",
        "float64",
    ):  # the float64 ones last: they convert the model
        if name not in runs:
            continue
        if name == "mixed64":
            model.double()
            encoder_forward = model.encoder.forward
            model.encoder.float()
            model.encoder.forward = lambda x, f=encoder_forward: tuple(y.double() for y in f(x.float()))
        if name == "float64":
            model.encoder.forward = type(model.encoder).forward.__get__(model.encoder)
            model.double()
        out, inter = run(
            model,
            inputs,
            torch.float32 if name in ("float32", "geometry64") else torch.float64,
            geometry64=name == "geometry64",
        )
        result[f"outputs_{name}"], result[f"intermediate_{name}"] = out, inter
    return result


if __name__ == "__main__":
    sys.exit(main())
