"""`flow train` stopped by a signal: a tiny training in a subprocess gets SIGINT once its loss log
has a few rows, writes its checkpoint, optimiser state and loss log at the last finished step,
says where they are in one line and exits 130; run again it resumes from that step and SIGTERM
stops it the same way (exit 143)."""

from __future__ import annotations

import csv
import json
import math
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import dag
import executor

pytest.importorskip("diffusers", reason="the diffusion extra is not installed")

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A config whose datagen stage (impl folder: one photo and its mask, 2 samples at 32 px)
    is computed: the smallest training set `flow train` takes."""
    import cv2

    tmp = tmp_path_factory.mktemp("train")
    photos = tmp / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (96, 128, 3)).astype(np.float32), (0, 0), 3)
    mask = np.zeros((96, 128), np.uint8)
    mask[40:56, 56:68] = 255
    cv2.imwrite(str(photos / "a.jpg"), img.astype(np.uint8))
    cv2.imwrite(str(photos / "a_mask.png"), mask)
    cfg = tmp / "train.yaml"
    cfg.write_text(textwrap.dedent(f"""
        store: {tmp / 'st'}
        datagen: {{impl: folder, path: {photos}, samples: 2, size: 32}}
    """))
    executor.run(dag.plan(dag.load_config(cfg), until="datagen"), quiet=True)
    return cfg


def _start(cfg: Path, out: Path) -> subprocess.Popen:
    # 16 px batches of 1 (a multiple of the tiny net's factor): each step takes milliseconds;
    # --every far beyond what runs, so only the interruption writes the checkpoint
    return subprocess.Popen([sys.executable, "-m", "cli", "train", "f_br", str(cfg), "--tiny",
                             "--size", "16", "--batch", "1", "--steps", "100000", "--every",
                             "100000", "-o", str(out)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _rows(log: Path) -> list[dict]:
    if not log.is_file():
        return []
    with open(log) as f:
        return [r for r in csv.DictReader(f) if r.get("loss")]


def _stop_after(proc: subprocess.Popen, log: Path, rows: int, sig: int) -> tuple[str, str]:
    """Send sig once the live loss log holds `rows` rows; (stdout, stderr) of the process."""
    t0 = time.monotonic()
    while len(_rows(log)) < rows:
        if proc.poll() is not None:
            pytest.fail(f"training ended before {rows} steps: {proc.communicate()[1][-2000:]}")
        if time.monotonic() - t0 > 180:
            proc.kill()
            pytest.fail(f"no {rows} loss rows in 180 s")
        time.sleep(0.05)
    proc.send_signal(sig)
    return proc.communicate(timeout=120)


def _check_written(folder: Path, err: str, signame: str) -> int:
    """The one-line message and what it names; returns the checkpoint's step."""
    import torch

    from stages.enhance._diffusion_net import load_checkpoint

    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.startswith("flow:")]
    assert len(lines) == 1, err[-2000:]
    assert "Traceback" not in err and "Aborted" not in err
    assert f"interrupted ({signame})" in lines[0]
    assert str(folder / "checkpoint") in lines[0] and str(folder / "loss.csv") in lines[0]
    net, extra = load_checkpoint(folder / "checkpoint")
    step = int(extra["step"])
    assert extra["net"] == "f_br" and extra["size"] == 16 and f"at step {step} of" in lines[0]
    state = torch.load(folder / "state.pt", weights_only=False)
    assert int(state["step"]) == step and state["opt"]["state"]      # the optimiser's moments
    rows = _rows(folder / "loss.csv")               # rewritten at the checkpoint's step
    assert [int(r["step"]) for r in rows] == list(range(1, step + 1))
    assert all(math.isfinite(float(r["loss"])) for r in rows)
    assert json.loads((folder / "summary.json").read_text())["interrupted"] == signame
    return step


@pytest.mark.slow
def test_sigint_and_sigterm_write_checkpoint_and_loss_log_and_resume(data, tmp_path):
    folder = tmp_path / "f_br"
    proc = _start(data, tmp_path)
    _, err = _stop_after(proc, folder / "loss.csv", 3, signal.SIGINT)
    assert proc.returncode == 130, err[-2000:]
    first = _check_written(folder, err, "SIGINT")
    assert first >= 3
    # the same command resumes from that step; SIGTERM (what a scheduler sends) stops it too
    proc = _start(data, tmp_path)
    _, err = _stop_after(proc, folder / "loss.csv", first + 2, signal.SIGTERM)
    assert proc.returncode == 143, err[-2000:]
    assert _check_written(folder, err, "SIGTERM") >= first + 2


def test_stop_signals_wait_for_a_held_block_and_restore_the_handlers():
    """SIGTERM becomes KeyboardInterrupt; inside held() a signal waits for the block's end (a
    step's update, a checkpoint), or is forgotten (then_raise=False: the final save)."""
    import os

    from cli.train import _StopSignals

    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with _StopSignals() as stop:
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        assert stop.signum == signal.SIGTERM
        finished = False
        with pytest.raises(KeyboardInterrupt):
            with stop.held():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)
                finished = True
        assert finished and stop.signum == signal.SIGINT
        with stop.held(then_raise=False):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before
