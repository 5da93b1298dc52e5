from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from ferry_robot.preprocess import Preprocess
from models import registry
from optimize import augment, trainer

REPO = Path(__file__).resolve().parents[1]


def _data(n: int = 96, seed: int = 0):
    rng = np.random.default_rng(seed)
    y = rng.integers(0, 7, n)
    x = rng.integers(0, 256, (n, 48, 48), dtype=np.uint8)
    x[:, :8, :8] = (y * 36)[:, None, None]  # a learnable cue
    return x, y


def _fit(work: Path, epochs: int, max_run: int | None = None, seed: int = 0):
    torch.manual_seed(0)
    model = registry.build("fer_vgg", widths=(4, 8), depth=1)
    x, y = _data()
    cfg = trainer.LoopConfig(epochs=epochs, batch_size=32, lr=3e-3, threads=1, seed=seed, patience=100)
    st = trainer.fit(model, x, y, x[:32], y[:32], Preprocess(), cfg, augment.AugConfig(), work,
                     fingerprint={"t": 1}, max_epochs_this_run=max_run)
    return model, st


def test_resume_continues_from_the_last_epoch_and_matches_an_uninterrupted_run(tmp_path: Path) -> None:
    full, st_full = _fit(tmp_path / "full", 3)
    _, st1 = _fit(tmp_path / "resumed", 3, max_run=1)  # the run "dies" after epoch 1
    assert st1.epoch == 1
    resumed, st2 = _fit(tmp_path / "resumed", 3)
    assert st2.epoch == 3 and len(st2.history) == 3
    assert st2.history[0] == st1.history[0]
    for (k, a), (_, b) in zip(full.state_dict().items(), resumed.state_dict().items()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=k)


def test_resume_state_in_parts_each_under_the_limit_resumes_exactly(tmp_path: Path, monkeypatch) -> None:
    """A resume state larger than RESUME_PART_BYTES is split into part files (so a run's work/ folder can be
    committed and continued next session); resuming from the parts is bit-identical to an uninterrupted run."""
    from safetensors import safe_open

    limit = 2000  # bytes of tensors per file; the torch RNG state (~5 kB) is over it and gets a file to itself
    monkeypatch.setattr(trainer, "RESUME_PART_BYTES", limit)
    full, _ = _fit(tmp_path / "full", 3)
    _fit(tmp_path / "resumed", 3, max_run=1)
    work = tmp_path / "resumed"
    parts = sorted(work.glob("resume.e*.part*.safetensors"))
    assert len(parts) >= 2 and all(".e0001." in p.name for p in parts)
    for f in [work / "resume.safetensors", *parts]:
        with safe_open(str(f), framework="pt") as st:
            sizes = [st.get_tensor(k).numel() * st.get_tensor(k).element_size() for k in st.keys()]
        assert sum(sizes) <= limit or len(sizes) == 1, (f.name, sizes)
    with safe_open(str(work / "resume.safetensors"), framework="pt") as st:
        assert json.loads(st.metadata()["ferry_resume"])["parts"] == [p.name for p in parts]

    missing = parts[-1].read_bytes()
    parts[-1].unlink()
    with pytest.raises(RuntimeError, match=f"its part {parts[-1].name} is missing"):
        _fit(work, 3)
    parts[-1].write_bytes(missing)
    resumed, st = _fit(work, 3)
    assert st.epoch == 3
    left = sorted(work.glob("resume.e*.part*.safetensors"))
    assert left and all(".e0003." in p.name for p in left)  # earlier epochs' parts are gone
    for (k, a), (_, b) in zip(full.state_dict().items(), resumed.state_dict().items()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=k)


def test_resume_refuses_a_different_run(tmp_path: Path) -> None:
    _fit(tmp_path / "w", 2, max_run=1)
    torch.manual_seed(0)
    model = registry.build("fer_vgg", widths=(4, 8), depth=1)
    x, y = _data()
    with pytest.raises(RuntimeError, match="belongs to another run"):
        trainer.fit(model, x, y, x, y, Preprocess(), trainer.LoopConfig(epochs=2, threads=1), augment.AugConfig(),
                    tmp_path / "w", fingerprint={"t": 2})


_KILL_SCRIPT = textwrap.dedent("""
    import sys, time, numpy as np, torch
    from ferry_robot.preprocess import Preprocess
    from models import registry
    from optimize import augment, trainer
    work, epochs = sys.argv[1], int(sys.argv[2])
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    y = rng.integers(0, 7, 256); x = rng.integers(0, 256, (256, 48, 48), dtype=np.uint8)
    m = registry.build("fer_vgg", widths=(4, 8), depth=1)
    slow = lambda logits, yy, idx, ep, p: (time.sleep(0.05), torch.nn.functional.cross_entropy(logits, yy))[1]
    st = trainer.fit(m, x, y, x[:32], y[:32], Preprocess(), trainer.LoopConfig(epochs=epochs, batch_size=32,
                     threads=1, patience=100), augment.AugConfig(), work, loss_fn=slow, fingerprint={"k": 1})
    print("EPOCHS", st.epoch, len(st.history))
""")


@pytest.mark.slow
def test_kill_9_mid_run_loses_at_most_one_epoch(tmp_path: Path) -> None:
    script = tmp_path / "train.py"
    script.write_text(_KILL_SCRIPT)
    work = tmp_path / "work"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.Popen([sys.executable, str(script), str(work), "4"], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL)
    resume = work / "resume.safetensors"
    deadline = time.time() + 120
    while not resume.exists() and time.time() < deadline and p.poll() is None:
        time.sleep(0.05)
    assert resume.exists(), "the run never checkpointed"
    time.sleep(0.3)  # inside epoch 2
    p.send_signal(signal.SIGKILL)
    p.wait()
    from safetensors import safe_open

    with safe_open(str(resume), framework="pt") as f:
        done = json.loads(f.metadata()["ferry_resume"])["state"]["epoch"]
    assert 1 <= done < 4
    out = subprocess.run([sys.executable, str(script), str(work), "4"], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "EPOCHS 4 4" in out.stdout
    assert not list(work.glob(".tmp-*"))  # no half-written file left looking complete
    assert load_file(str(resume))  # still a valid safetensors file


def test_augmentation_is_reproducible_from_seed_and_epoch() -> None:
    cfg = augment.AugConfig()
    a = augment.sample_params(50, cfg, augment.epoch_generator(3, 7))
    b = augment.sample_params(50, cfg, augment.epoch_generator(3, 7))
    c = augment.sample_params(50, cfg, augment.epoch_generator(3, 8))
    assert torch.equal(a, b) and not torch.equal(a, c)
    imgs = torch.from_numpy(_data(50)[0])
    out = augment.apply(imgs, a)
    assert out.shape == (50, 1, 48, 48) and float(out.min()) >= 0 and float(out.max()) <= 255
    flipped = torch.zeros(1, augment.N_PARAMS)
    flipped[0, augment.SCALE] = flipped[0, augment.CONTRAST] = flipped[0, augment.FLIP] = 1
    torch.testing.assert_close(augment.apply(imgs[:1], flipped)[0, 0], imgs[0].float().flip(-1), atol=1e-3,
                               rtol=0)


def test_resume_ignores_execution_only_settings(tmp_path: Path) -> None:
    """A run started with bf16 on an AMX host resumes in fp32 with other threads elsewhere (same recipe)."""
    x, y = _data()
    base = dict(epochs=2, batch_size=32, lr=3e-3, seed=0, patience=100)
    fp = {"config": {"loop": {**base, "bf16": True, "threads": 2}}}
    torch.manual_seed(0)
    trainer.fit(registry.build("fer_vgg", widths=(4, 8), depth=1), x, y, x[:32], y[:32], Preprocess(),
                trainer.LoopConfig(**base, bf16=True, threads=1), augment.AugConfig(), tmp_path,
                fingerprint=fp, max_epochs_this_run=1)
    fp2 = {"config": {"loop": {**base, "bf16": False, "threads": 1}}}
    st = trainer.fit(registry.build("fer_vgg", widths=(4, 8), depth=1), x, y, x[:32], y[:32], Preprocess(),
                     trainer.LoopConfig(**base, bf16=False, threads=1), augment.AugConfig(), tmp_path,
                     fingerprint=fp2)
    assert st.epoch == 2 and len(st.history) == 2
    fp3 = {"config": {"loop": {**base, "lr": 1e-3, "bf16": False, "threads": 1}}}  # a real change is refused
    with pytest.raises(RuntimeError, match="belongs to another run"):
        trainer.fit(registry.build("fer_vgg", widths=(4, 8), depth=1), x, y, x[:32], y[:32], Preprocess(),
                    trainer.LoopConfig(**{**base, "lr": 1e-3}, threads=1), augment.AugConfig(), tmp_path,
                    fingerprint=fp3)
