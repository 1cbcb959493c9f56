"""The trainer and its CLI: end to end on CPU, resume exactness, config errors, DDP on gloo."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("kornia")

from crossdepth_ops.train import trainer as trainer_mod  # noqa: E402
from crossdepth_ops.train.__main__ import main  # noqa: E402
from crossdepth_ops.train.config import TrainConfig, load_config  # noqa: E402
from crossdepth_ops.train.trainer import Trainer  # noqa: E402

# 24 x 40 images (the "paper" token grid), the default tiny model, 3 frames.
TINY = {"image_size": [24, 40], "device": "cpu", "train_frames": 3, "eval_frames": 1}
COLUMNS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "depth_cons")


def _write(path: Path, data: dict) -> Path:
    path.write_text(json.dumps(data))
    return path


def test_cli_end_to_end_writes_checkpoint_metrics_and_plot(tmp_path: Path, capsys) -> None:
    config = {
        **TINY,
        "epochs": 2,
        "steps_per_epoch": 2,
        "checkpoint_every": 2,
        "eval_every": 2,
        "autocast": "bfloat16",  # CPU bf16 autocast
    }
    out = tmp_path / "run"
    rc = main(
        ["--config", str(_write(tmp_path / "c.json", config)), "--out", str(out), "--no-progress"]
    )
    assert rc == 0
    for name in ("config.json", "last.pt", "metrics.json", "curves.png"):
        assert (out / name).is_file(), name
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [
        "step_000002.pt",
        "step_000004.pt",
    ]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["step"] == 4 and metrics["world_size"] == 1
    assert [r["step"] for r in metrics["eval_history"]] == [0, 2, 4]
    assert [r["step"] for r in metrics["loss_history"]] == [1, 2, 3, 4]
    for key in COLUMNS:
        assert isinstance(metrics["final"][key], float), key
        assert metrics["final"][key] == metrics["final"][key], key  # not NaN
    assert 0.0 <= metrics["final"]["a1"] <= metrics["final"]["a2"] <= metrics["final"]["a3"] <= 1
    assert load_config(out / "config.json") == TrainConfig.from_dict(config)
    state = torch.load(out / "last.pt", weights_only=True)
    assert state["step"] == 4 and state["epoch"] == 2
    assert set(state) >= {"model", "pose_net", "optimizer", "scheduler", "step", "epoch"}
    # StepLR x0.1 after 3/4 of the 2 epochs, i.e. after epoch 2.
    assert state["optimizer"]["param_groups"][0]["lr"] == pytest.approx(1e-5)
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 4 and set(summary["final"]) == set(COLUMNS)


@pytest.mark.parametrize("gt_pose", [False, True], ids=["posenet", "gt_pose"])
def test_resume_continues_exactly(tmp_path: Path, gt_pose: bool) -> None:
    # 4 epochs of 1 step: the learning rate drops after step 3, past the resume point.
    config = TrainConfig.from_dict(
        {**TINY, "epochs": 4, "steps_per_epoch": 1, "batch_size": 2, "gt_pose": gt_pose, "seed": 3}
    )
    straight = Trainer(config, tmp_path / "straight", progress=False)
    straight.fit()
    first = Trainer(config, tmp_path / "split", progress=False)
    first.fit(stop_at=2)
    assert first.step == 2
    resumed = Trainer(
        config, tmp_path / "split", resume=tmp_path / "split" / "last.pt", progress=False
    )
    assert resumed.step == 2
    resumed.fit()
    assert resumed.step == straight.step == 4
    for a, b in ((straight.depth_net, resumed.depth_net), (straight.pose_net, resumed.pose_net)):
        if a is None:
            assert b is None
            continue
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys()
        for key in sa:
            assert torch.equal(sa[key], sb[key]), key
    oa, ob = straight.optimizer.state_dict(), resumed.optimizer.state_dict()
    for idx, st in oa["state"].items():
        assert torch.equal(st["exp_avg"], ob["state"][idx]["exp_avg"])
    assert straight._lr() == resumed._lr() == pytest.approx(1e-5)
    assert straight.history["loss"] == resumed.history["loss"]
    # The weights did move: the comparison is not between two untrained networks.
    fresh = Trainer(config, tmp_path / "fresh", progress=False).depth_net.state_dict()
    assert any(not torch.equal(fresh[k], v) for k, v in straight.depth_net.state_dict().items())


def test_resume_with_other_pose_source_is_refused(tmp_path: Path) -> None:
    base = {**TINY, "epochs": 1, "steps_per_epoch": 1}
    Trainer(TrainConfig.from_dict({**base, "gt_pose": True}), tmp_path, progress=False).fit()
    with pytest.raises(ValueError, match="gt_pose"):
        Trainer(TrainConfig.from_dict(base), tmp_path, resume=tmp_path / "last.pt")


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"image_size": [30, 40]}, "image_size"),
        ({"layout": "kitti"}, "layout"),
        ({"train_frames": 1}, "train_frames"),
        ({"epochs": 0}, "epochs"),
        ({"steps_per_epoch": 2.5}, "steps_per_epoch"),
        ({"batch_size": True}, "batch_size"),
        ({"lr": -1e-4}, "lr"),
        ({"lr": float("nan")}, "lr"),
        ({"autocast": "float8"}, "autocast"),
        ({"checkpoint_every": -1}, "checkpoint_every"),
        ({"device": "tpu"}, "device"),
        ({"gt_pose": "yes"}, "gt_pose"),
        ({"model": {"max_depht": 80.0}}, "model.max_depht"),
        ({"encoder": {"patch": 8}}, "encoder.patch"),
        ({"stepz": 3}, "stepz"),
    ],
)
def test_config_errors_name_the_field(data: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        TrainConfig.from_dict(data)


def test_cli_reports_bad_config(tmp_path: Path, capsys) -> None:
    rc = main(["--config", str(_write(tmp_path / "c.json", {"lr": 0})), "--out", str(tmp_path)])
    assert rc == 2
    assert "lr must be" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{not json")
    assert main(["--config", str(tmp_path / "bad.json")]) == 2
    assert "not valid JSON" in capsys.readouterr().err


def test_optional_tqdm_and_matplotlib(tmp_path: Path, monkeypatch, capsys) -> None:
    trainer = Trainer(
        TrainConfig.from_dict({**TINY, "epochs": 1, "steps_per_epoch": 1}), tmp_path, progress=False
    )
    monkeypatch.setitem(sys.modules, "tqdm", None)  # import tqdm raises ImportError
    assert trainer_mod._progress_bar(3, True) is None
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    assert trainer.plot(tmp_path / "curves.png") is False
    assert "matplotlib is not installed" in capsys.readouterr().err
    assert not (tmp_path / "curves.png").exists()


def _emulate_ddp(config: TrainConfig, out: Path, world_size: int) -> Trainer:
    """One process doing what DDP does: each step averages the ranks' gradients."""
    emu = Trainer(config, out, progress=False)
    params = [p for p in emu.objective.parameters() if p.requires_grad]
    for _ in range(config.total_steps):
        grads = []
        for rank in range(world_size):
            emu.rank = rank  # sample_batch draws rank ``rank``'s batch
            terms = emu.objective(**emu.sample_batch(emu.step))
            grads.append(torch.autograd.grad(terms["total"], params, allow_unused=True))
        emu.rank = 0
        for p, *gs in zip(params, *grads, strict=True):
            p.grad = None if gs[0] is None else sum(gs) / world_size
        emu.optimizer.step()
        emu.step += 1
        if emu.step % config.steps_per_epoch == 0:
            emu.scheduler.step()
    return emu


def test_ddp_two_processes_on_gloo(tmp_path: Path) -> None:
    if not (torch.distributed.is_available() and torch.distributed.is_gloo_available()):
        pytest.skip("torch.distributed with gloo is not available on this platform")
    # 4 frames: targets 1 and 2, so the two ranks draw different batches at these seeds.
    data = {
        **TINY,
        "train_frames": 4,
        "epochs": 1,
        "steps_per_epoch": 2,
        "checkpoint_every": 1,
        "gt_pose": True,
        "seed": 1,
    }
    config = TrainConfig.from_dict(data)
    out = tmp_path / "ddp"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
        "-m", "crossdepth_ops.train", "--config", str(_write(tmp_path / "c.json", data)),
        "--out", str(out), "--no-progress",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-4000:]
    state = torch.load(out / "last.pt", weights_only=True)
    assert state["world_size"] == 2 and state["step"] == 2
    assert (out / "checkpoints" / "step_000001.pt").is_file()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["world_size"] == 2 and metrics["step"] == 2

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the workers, so that the arithmetic matches
    try:
        emu = _emulate_ddp(config, tmp_path / "emu", 2)
    finally:
        torch.set_num_threads(threads)
    # The ranks' batches differ, so matching the average of their gradients is the check.
    batches = []
    for rank in (0, 1):
        emu.rank = rank
        batches.append(torch.stack([emu.sample_batch(step)["images"] for step in (0, 1)]))
    emu.rank = 0
    assert not torch.equal(*batches)
    for key, value in emu.depth_net.state_dict().items():
        assert torch.allclose(state["model"][key], value, rtol=0, atol=1e-6), key


def test_training_improves_held_out_abs_rel(tmp_path: Path) -> None:
    # Ground-truth ego motion and lr 1e-3 (1e-4 for the last 10 steps): 40 steps take the
    # held-out abs_rel (another scene) from about 5.2 to about 0.7.
    config = TrainConfig.from_dict(
        {**TINY, "epochs": 4, "steps_per_epoch": 10, "lr": 1e-3, "gt_pose": True}
    )
    metrics = Trainer(config, tmp_path, progress=False).fit()
    assert metrics["final"]["abs_rel"] < 0.3 * metrics["untrained"]["abs_rel"], metrics["final"]
    photometric = [r["photometric"] for r in metrics["loss_history"]]
    assert sum(photometric[-5:]) / 5 < 0.7 * photometric[0], photometric
