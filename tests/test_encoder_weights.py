"""ImageNet initialisation of the encoder (torchvision's weights API, a local file, failures) and the trunk's
TensorFlow 'SAME' padding (efficientnet_pytorch's, computed for the native resolution): no internet needed."""

import os

import pytest
import torch
import torch.nn.functional as F
import torchvision

from stp3.config import ConfigError, load_config
from stp3.errors import UserError
from stp3.models.encoder import (
    Encoder,
    _StaticPadConv2d,
    apply_tf_same_padding,
    efficientnet_pytorch_to_torchvision,
    pretrained_weights_path,
)

B0 = "model.encoder.name=efficientnet_b0"  # tiny's trunk is a MobileNetV3; these tests are EfficientNet's


def _offline(monkeypatch):
    def download(url, *a, **k):
        raise OSError(f"<urlopen error [Errno -3] Temporary failure in name resolution> ({url})")

    monkeypatch.setattr(torch.hub, "download_url_to_file", download)


def _random_b0_state(seed=0):
    torch.manual_seed(seed)
    return torchvision.models.efficientnet_b0(weights=None).state_dict()


def _trunk_equal(enc, state):
    got = enc.state_dict()
    names = [k for k in state if k.startswith(tuple(f"features.{s}." for s in range(6)))]
    assert names
    for k in names:
        ours = ("stem." if int(k.split(".")[1]) <= 3 else "deep.") + k[len("features.") :]
        assert torch.equal(got[ours], state[k]), k


def test_download_failure_names_both_ways(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    _offline(monkeypatch)
    cfg = load_config("tiny", [B0, "model.encoder.pretrained=true"])
    with pytest.raises(UserError) as e:
        Encoder(cfg)
    msg = str(e.value)
    assert "\n" not in msg
    assert pretrained_weights_path("efficientnet_b0") in msg and "model.encoder.weights=PATH" in msg
    assert "name resolution" in msg


def test_weights_api_reads_torchvisions_cache(tmp_path, monkeypatch):
    # what a finished download leaves behind: the file under $TORCH_HOME/hub/checkpoints
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    _offline(monkeypatch)
    state = _random_b0_state(1)
    path = pretrained_weights_path("efficientnet_b0")
    os.makedirs(os.path.dirname(path))
    torch.save(state, path)
    _trunk_equal(Encoder(load_config("tiny", [B0, "model.encoder.pretrained=true"])), state)


def test_local_weights_file(tmp_path, monkeypatch):
    _offline(monkeypatch)
    state = _random_b0_state(2)
    torch.save(state, tmp_path / "b0.pth")
    cfg = load_config(
        "tiny", [B0, "model.encoder.pretrained=true", f"model.encoder.weights={tmp_path / 'b0.pth'}"]
    )
    _trunk_equal(Encoder(cfg), state)


def test_local_weights_file_errors(tmp_path):
    def enc(path):
        return Encoder(
            load_config("tiny", [B0, "model.encoder.pretrained=true", f"model.encoder.weights={path}"])
        )

    with pytest.raises(UserError, match="no file"):
        enc(tmp_path / "missing.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a torch file")
    with pytest.raises(UserError, match="not a readable state dict"):
        enc(tmp_path / "junk.pth")
    torch.manual_seed(0)
    torch.save(torchvision.models.efficientnet_b1(weights=None).state_dict(), tmp_path / "b1.pth")
    with pytest.raises(UserError, match="does not fit torchvision's efficientnet_b0"):
        enc(tmp_path / "b1.pth")
    with pytest.raises(ConfigError, match="pretrained is false"):
        load_config("tiny", [B0, f"model.encoder.weights={tmp_path / 'b1.pth'}"])


def test_efficientnet_pytorch_names_are_translated():
    # efficientnet_pytorch's names for the first blocks of B0 (stage 1: no expand conv; stage 2: expand conv)
    net = torchvision.models.efficientnet_b0(weights=None)
    t = torch.zeros(1)
    state = {
        "_conv_stem.weight": t,
        "_bn0.running_var": t,
        "_blocks.0._depthwise_conv.weight": t,
        "_blocks.0._bn1.bias": t,
        "_blocks.0._se_reduce.weight": t,
        "_blocks.0._se_expand.bias": t,
        "_blocks.0._project_conv.weight": t,
        "_blocks.0._bn2.weight": t,
        "_blocks.1._expand_conv.weight": t,
        "_blocks.1._bn0.weight": t,
        "_blocks.1._depthwise_conv.weight": t,
        "_blocks.1._se_reduce.bias": t,
        "_blocks.2._project_conv.weight": t,
        "_blocks.2._expand_conv.weight": t,
        "_conv_head.weight": t,
        "_bn1.num_batches_tracked": t,
        "_fc.bias": t,
    }
    out = set(efficientnet_pytorch_to_torchvision(state, net))
    assert out == {
        "features.0.0.weight",
        "features.0.1.running_var",
        "features.1.0.block.0.0.weight",
        "features.1.0.block.0.1.bias",
        "features.1.0.block.1.fc1.weight",
        "features.1.0.block.1.fc2.bias",
        "features.1.0.block.2.0.weight",
        "features.1.0.block.2.1.weight",
        "features.2.0.block.0.0.weight",
        "features.2.0.block.0.1.weight",
        "features.2.0.block.1.0.weight",
        "features.2.0.block.2.fc1.bias",
        "features.2.1.block.3.0.weight",
        "features.2.1.block.0.0.weight",
        "features.8.0.weight",
        "features.8.1.num_batches_tracked",
        "classifier.1.bias",
    }
    assert out <= set(net.state_dict())
    with pytest.raises(UserError, match="unknown tensor"):
        efficientnet_pytorch_to_torchvision({"_blocks.0._weird.weight": t}, net)


# TF "SAME" for a native n x n input: total pad = max((ceil(n / s) - 1) s + k - n, 0), split (total // 2, rest).
# B0 at 224: stem k3 s2 at 224 -> 1 -> (0, 1); stage 2 k3 s2 at 112 -> (0, 1); stage 3 k5 s2 at 56 -> 3 -> (1, 2);
# stage 4 k3 s2 at 28 -> (0, 1); stage 6 k5 s2 at 14 -> 3 -> (1, 2). B4 at 380: stem (0, 1); stage 2 at 190
# (0, 1); stage 3 k5 s2 at 95 -> 4 -> (2, 2), torchvision's own; stage 4 at 48 (0, 1); stage 6 k5 s2 at 24 (1, 2).
@pytest.mark.parametrize(
    "name,native,expected",
    [
        (
            "efficientnet_b0",
            224,
            {
                "0.0": (0, 1),
                "2.0.block.1.0": (0, 1),
                "3.0.block.1.0": (1, 2),
                "4.0.block.1.0": (0, 1),
                "6.0.block.1.0": (1, 2),
            },
        ),
        (
            "efficientnet_b4",
            380,
            {"0.0": (0, 1), "2.0.block.1.0": (0, 1), "4.0.block.1.0": (0, 1), "6.0.block.1.0": (1, 2)},
        ),
    ],
)
def test_tf_same_padding_of_the_native_resolution(name, native, expected):
    net = torchvision.models.get_model(name, weights=None)
    apply_tf_same_padding(net.features, native)
    padded = {n: m for n, m in net.features.named_modules() if isinstance(m, _StaticPadConv2d)}
    assert set(padded) == set(expected)
    for n, (before, after) in expected.items():
        m = padded[n]
        assert m.static_pad == (before, after, before, after), n
        x = torch.randn(1, m.in_channels, 14, 18)
        torch.testing.assert_close(
            m(x),
            F.conv2d(
                F.pad(x, (before, after, before, after)), m.weight, m.bias, m.stride, 0, m.dilation, m.groups
            ),
        )


@pytest.mark.parametrize(
    "name,c8,c16",
    [("efficientnet_b0", 40, 112), ("mobilenet_v3_large", 40, 112), ("mobilenet_v3_small", 24, 48)],
)
def test_trunks_are_cut_at_strides_8_and_16(name, c8, c16):
    """Each trunk's two taps are at 1/8 and 1/16 of a 64 x 128 image, with the channels of torchvision's blocks
    there (its published architecture tables); the encoder's outputs are at stride 8."""
    cfg = load_config("tiny", [f"model.encoder.name={name}"])
    enc = Encoder(cfg)
    x8 = enc.stem(torch.randn(1, 3, 64, 128))
    assert tuple(x8.shape[1:]) == (c8, 8, 16)
    assert tuple(enc.deep(x8).shape[1:]) == (c16, 4, 8)
    feat, depth = enc(torch.randn(2, 3, 64, 128))
    assert feat.shape == (2, cfg.model.encoder.out_channels, 8, 16)
    assert depth.shape == (2, cfg.depth_bins, 8, 16)


def test_mobilenet_weights_file_fills_the_kept_blocks(tmp_path, monkeypatch):
    _offline(monkeypatch)
    torch.manual_seed(3)
    state = torchvision.models.mobilenet_v3_large(weights=None).state_dict()
    torch.save(state, tmp_path / "m.pth")
    cfg = load_config(
        "tiny",
        [
            "model.encoder.name=mobilenet_v3_large",
            "model.encoder.pretrained=true",
            f"model.encoder.weights={tmp_path / 'm.pth'}",
        ],
    )
    got = Encoder(cfg).state_dict()
    for k, v in state.items():
        if k.startswith("features.") and int(k.split(".")[1]) <= 12:
            ours = ("stem." if int(k.split(".")[1]) <= 6 else "deep.") + k[len("features.") :]
            assert torch.equal(got[ours], v), k


@pytest.mark.parametrize(
    "override,match",
    [
        (["model.encoder.name=resnet18"], "model.encoder.name"),
        (["model.encoder.name=mobilenet_v3_small", "model.encoder.padding=tf_same"], "tf_same"),
    ],
)
def test_unknown_trunk_and_tf_same_on_mobilenet_are_refused(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config("tiny", override)
