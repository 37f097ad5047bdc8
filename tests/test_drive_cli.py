"""`stp3 drive` from the command line: bad inputs give one line; dataroot worlds rebuild from their seed; the
model and ego-MLP agents run from checkpoints saved the way stp3.training saves them (random tiny weights)."""

import json

import pytest

# ---------------------------------------------------------------------------------------------- CLI


def _cli(argv, capsys):
    from stp3cli.main import main

    with pytest.raises(SystemExit) as e:
        main(["drive"] + argv)
    cap = capsys.readouterr()
    return e.value.code, cap.out, cap.err


def _tiny_cfg():
    from stp3.config import load_config

    return load_config("tiny", ["planning.n_samples=30"])


def _save(path, model, cfg, stage):
    from stp3.checkpoint import save_checkpoint
    from stp3.config import config_to_dict

    save_checkpoint(
        path, {"model": model.state_dict(), "config": config_to_dict(cfg), "stage": stage, "step": 0}
    )
    return path


def test_bad_inputs_give_one_line(tmp_path, capsys):
    from stp3.builders import build_model

    code, _, err = _cli(["--world", "synthetic:0", "--agent", "foo", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and err.strip().count("\n") == 0 and "unknown agent 'foo'" in err
    cfg = _tiny_cfg()
    ckpt = _save(tmp_path / "tiny.pt", build_model(cfg, "ego-mlp"), cfg, "ego-mlp")
    code, _, err = _cli(
        [
            "--world",
            "synthetic:0",
            "--agent",
            "ego-mlp",
            "--checkpoint",
            str(ckpt),
            "--config",
            "paper",
            "--out",
            str(tmp_path / "o"),
        ],
        capsys,
    )
    assert code == 2 and err.strip().count("\n") == 0 and "trained with another config" in err
    code, _, err = _cli(
        [
            "--world",
            "synthetic:0",
            "--agent",
            "model",
            "--checkpoint",
            str(ckpt),
            "--out",
            str(tmp_path / "o"),
        ],
        capsys,
    )
    assert code == 2 and "stage 'ego-mlp'" in err and err.strip().count("\n") == 0
    folder = tmp_path / "not-a-world"  # a folder, but no dataroot (the output beside it, not inside)
    folder.mkdir()
    code, _, err = _cli(["--world", str(folder), "--agent", "expert", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "not a nuScenes dataroot" in err


def test_dataroot_world_rebuilds_from_its_seed_and_needs_its_map(tmp_path, capsys):
    import shutil

    from data_tools.closed_loop.world_adapter import WorldError, open_world
    from data_tools.synthetic import generate_world

    root = tmp_path / "w"
    generate_world(root, n_scenes=1, samples_per_scene=2, image_size=(48, 27), seed=3)
    w = open_world(str(root))
    assert w.seed == 3 and w.image_size == (48, 27)
    shutil.rmtree(root / "maps" / "expansion")
    with pytest.raises(WorldError, match="has no map"):
        open_world(str(root))
    code, _, err = _cli(["--world", str(root), "--agent", "expert", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and err.strip().count("\n") == 0 and "has no map" in err


def test_model_and_ego_mlp_agents_drive_from_checkpoints(tmp_path, capsys):
    from stp3.builders import build_model

    cfg = _tiny_cfg()
    for stage, agent in (("planning", "model"), ("ego-mlp", "ego-mlp")):
        ckpt = _save(tmp_path / f"{stage}.pt", build_model(cfg, stage), cfg, stage)
        out = tmp_path / agent
        code, stdout, err = _cli(
            [
                "--world",
                "synthetic:0",
                "--image-size",
                "160x90",
                "--agent",
                agent,
                "--checkpoint",
                str(ckpt),
                "--routes",
                "1",
                "--seconds",
                "2",
                "--step-limit",
                "2",
                "--out",
                str(out),
            ]
            + (["--video"] if agent == "model" else []),
            capsys,
        )
        assert code == 0, err
        assert f"mean ({agent})" in stdout and "steps/s" in stdout
        res = json.loads(
            (out / "results.json").read_text(),
            parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"),
        )
        r = res["routes"][0]
        assert r["agent"] == agent and r["steps"] <= 2
        assert 0.0 <= r["scores"]["driving_score"] <= 100.0
    assert (tmp_path / "model" / "videos" / "route-000.mp4").stat().st_size > 0
    assert (tmp_path / "model" / "frames" / "route-000.png").is_file()
