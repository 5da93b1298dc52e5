from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from ferry_robot.preprocess import Preprocess
from models import registry
from optimize import augment, trainer

REPO = Path(__file__).resolve().parents[2]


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
    # each epoch says how much of its CPUs other processes took (host noise vs code), in CPUs' worth
    assert all(r["others_cpus"] is None or 0.0 <= r["others_cpus"] <= os.cpu_count() for r in st_full.history)
    for (k, a), (_, b) in zip(full.state_dict().items(), resumed.state_dict().items()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=k)


def test_a_deadline_stops_before_an_epoch_that_would_not_end_by_it_and_the_rerun_continues_exactly(
        tmp_path: Path, monkeypatch) -> None:
    """--stop-by (FERRY_STOP_BY): a resumed run whose recorded epochs say the next would end after the deadline
    stops before it, its resume state untouched; the same call without the deadline continues to the same weights
    as an uninterrupted run. A fresh run under a far deadline trains to the end."""
    from ferry import deadline

    full, _ = _fit(tmp_path / "full", 3)
    _fit(tmp_path / "cut", 3, max_run=1)
    resume = tmp_path / "cut" / "resume.safetensors"
    before = resume.read_bytes()
    monkeypatch.setenv(deadline.ENV, f"{time.time() + 3600:.0f}")
    monkeypatch.setattr(deadline, "FIRST_EPOCH_MARGIN", 1e6)  # epoch 1's recorded time x 1e6 > an hour
    with pytest.raises(deadline.StopBy) as e:
        _fit(tmp_path / "cut", 3)
    assert "stopped before epoch 2 of 3" in str(e.value) and str(tmp_path / "cut") in str(e.value)
    assert resume.read_bytes() == before
    _, st = _fit(tmp_path / "far", 3)  # nothing recorded, then this process's own (short) epochs: no stop
    assert st.epoch == 3
    monkeypatch.delenv(deadline.ENV)
    resumed, st = _fit(tmp_path / "cut", 3)
    assert st.epoch == 3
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
    with pytest.raises(trainer.ResumeError, match=f"its part {parts[-1].name} is missing"):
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
    with pytest.raises(trainer.ResumeError, match="belongs to another run"):
        trainer.fit(model, x, y, x, y, Preprocess(), trainer.LoopConfig(epochs=2, threads=1), augment.AugConfig(),
                    tmp_path / "w", fingerprint={"t": 2})


def _meta_edit(edit):
    def apply(path: Path) -> None:
        from safetensors import safe_open
        from safetensors.torch import save_file

        with safe_open(str(path), framework="pt") as f:
            meta = json.loads(f.metadata()["ferry_resume"])
            tensors = {k: f.get_tensor(k) for k in f.keys()}
        edit(meta)
        save_file(tensors, str(path), metadata={"ferry_resume": json.dumps(meta)})
    return apply


def _state(**kw):
    return _meta_edit(lambda m: m["state"].update(kw))


def _write(data: bytes):
    return lambda path: path.write_bytes(data)


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:200])


def _symlink(path: Path) -> None:
    real = path.with_name("elsewhere.safetensors")
    path.rename(real)
    path.symlink_to(real)


def _fifo(path: Path) -> None:
    path.unlink()
    os.mkfifo(path)


def _no_meta(path: Path) -> None:
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(path))


def _other_model(path: Path) -> None:  # the same fingerprint, another architecture's tensors
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    tensors = {k: (torch.zeros(3, *v.shape[1:]) if k.startswith("model.") and v.ndim > 1 else v)
               for k, v in tensors.items()}
    save_file(tensors, str(path), metadata=meta)


BAD_RESUMES = [  # (id, how the state is spoiled, fragment of the one-line error); each found before training
    ("empty", _write(b""), "not a readable resume state"),
    ("truncated", _truncate, "not a readable resume state"),
    ("garbage", _write(b"\x07" * 4096), "not a readable resume state"),
    ("no ferry metadata", _no_meta, "without ferry's resume metadata"),
    ("metadata not JSON", lambda p: _meta_edit(lambda m: None)(p) or _rewrite_raw(p, "{not json"),
     "without ferry's resume metadata"),
    ("part escapes the folder", _meta_edit(lambda m: m.update(parts=["../../etc/passwd"])), "its parts must be"),
    ("part absolute", _meta_edit(lambda m: m.update(parts=["/tmp/resume.e0001.part1.safetensors"])),
     "its parts must be"),
    ("part missing", _meta_edit(lambda m: m.update(parts=["resume.e0001.part1.safetensors"])), "is missing"),
    ("epoch 1e9", _state(epoch=10 ** 9), "more than this run's 3"),
    ("epoch float", _state(epoch=1.5), "out of range"),
    ("epoch negative", _state(epoch=-1), "out of range"),
    ("best epoch after epoch", _state(best_epoch=7), "out of range"),
    ("best_acc NaN", _state(best_acc=float("nan")), "out of range"),
    ("state key missing", _meta_edit(lambda m: m["state"].pop("step")), "must have exactly"),
    ("state key unknown", _state(mood="good"), "must have exactly"),
    ("another run", _meta_edit(lambda m: m["extra"].update(fingerprint={"t": 99})), "belongs to another run"),
    ("another model", _other_model, "do not fit this model"),
    ("symlink", _symlink, "not a regular file"),
    ("fifo", _fifo, "not a regular file"),
]


def _rewrite_raw(path: Path, raw_meta: str) -> None:
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(path), framework="pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    save_file(tensors, str(path), metadata={"ferry_resume": raw_meta})


@pytest.mark.parametrize("spoil, fragment", [c[1:] for c in BAD_RESUMES], ids=[c[0] for c in BAD_RESUMES])
def test_a_bad_resume_state_is_one_line_and_nothing_trains(tmp_path: Path, spoil, fragment) -> None:
    work = tmp_path / "w"
    _fit(work, 3, max_run=1)
    spoil(work / "resume.safetensors")
    with pytest.raises(trainer.ResumeError, match=fragment) as e:
        _fit(work, 3)
    assert "\n" not in str(e.value) and str(work) in str(e.value)


def test_two_trainings_into_one_folder_the_second_is_refused(tmp_path: Path) -> None:
    from ferry.io import Busy, folder_lock

    work = tmp_path / "w"
    with folder_lock(work, "training"):  # another process's run, as far as this one can tell (flock per open)
        with pytest.raises(Busy, match=f"{work}: another training .pid {os.getpid()}. is writing"):
            _fit(work, 1)
    _fit(work, 1)  # free again once the holder is done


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


def _framing_file(path: Path, rows) -> Path:
    path.write_text(json.dumps({"samples_k_dx_dy": rows}))
    return path


def test_framing_augmentation_draws_the_robots_scale_and_shift(tmp_path: Path) -> None:
    """With framing_p = 1 every face takes (SCALE, TX, TY) = (1/k, -dx, -dy) of a measured YuNet box-to-crop sample
    (within the jitter); framing_p = 0.5 mixes them with the uniform draw; the other columns are the same stream."""
    rows = [[1.25, 0.05, -0.04], [0.8, -0.02, 0.06]] * 15
    f = _framing_file(tmp_path / "framing.json", rows)
    base = augment.AugConfig(rotation=15.0, zoom=0.15, shift=0.12)
    framed = augment.AugConfig(rotation=15.0, zoom=0.15, shift=0.12, framing=str(f), framing_p=1.0,
                               framing_jitter=0.0)
    g = augment.sample_params(400, framed, augment.epoch_generator(0, 0))
    u = augment.sample_params(400, base, augment.epoch_generator(0, 0))
    got = {(round(float(a), 4), round(float(b), 4), round(float(c), 4))
           for a, b, c in g[:, [augment.SCALE, augment.TX, augment.TY]]}
    assert got == {(0.8, -0.05, 0.04), (1.25, 0.02, -0.06)}
    others = [c for c in range(augment.N_PARAMS) if c not in (augment.SCALE, augment.TX, augment.TY)]
    assert torch.equal(g[:, others], u[:, others])  # rotation, flip, photometric and erasing as without framing
    half = augment.sample_params(4000, replace(framed, framing_p=0.5, framing_sha256=""),
                                 augment.epoch_generator(0, 0))
    share = float(((half[:, augment.SCALE] - 0.8).abs() < 1e-6).float().mean()
                  + ((half[:, augment.SCALE] - 1.25).abs() < 1e-6).float().mean())
    assert 0.45 < share < 0.55
    jit = augment.sample_params(400, replace(framed, framing_jitter=0.02, framing_sha256=""),
                                augment.epoch_generator(0, 0))
    assert float((jit[:, augment.SCALE] - g[:, augment.SCALE]).abs().max()) <= 0.02 + 1e-6


def test_framing_file_is_pinned_and_checked(tmp_path: Path) -> None:
    rows = [[1.0 + i / 100, 0.0, 0.0] for i in range(30)]
    f = _framing_file(tmp_path / "framing.json", rows)
    cfg = augment.AugConfig(framing=str(f), framing_p=0.5)
    assert len(cfg.framing_sha256) == 64 and cfg.to_dict()["framing_sha256"] == cfg.framing_sha256
    assert "framing" not in augment.AugConfig().to_dict()  # records and cache keys of framing-free runs unchanged
    _framing_file(f, rows[:-1] + [[1.5, 0.0, 0.0]])  # another measurement under the same name
    with pytest.raises(ValueError, match="the config pins"):
        augment.AugConfig(framing=str(f), framing_p=0.5, framing_sha256=cfg.framing_sha256)
    for bad, match in [([[1.0, 0.0, 0.0]] * 5, ">= 20 rows"), ([[float("nan"), 0, 0]] * 30, "finite"),
                       ([[5.0, 0, 0]] * 30, "0.3 < k < 3"), ([[1.0, 0.9, 0]] * 30, r"\|dx\|")]:
        g = _framing_file(tmp_path / f"bad{len(match)}.json", bad)
        with pytest.raises(ValueError, match=match):
            augment.AugConfig(framing=str(g), framing_p=0.5)
    (tmp_path / "nosamples.json").write_text("{}")
    with pytest.raises(ValueError, match="no usable samples_k_dx_dy"):
        augment.AugConfig(framing=str(tmp_path / "nosamples.json"), framing_p=0.5)
    with pytest.raises(ValueError, match="framing_p must be in"):
        augment.AugConfig(framing=str(f), framing_p=1.5)


def test_frame_context_fills_only_what_lies_outside_the_face() -> None:
    """context_p = 1: a zoomed-out view keeps the face where the face is and shows a frame-like background (not the
    face's replicated border) around it; the first 12 columns are the same stream; each row depends on its own
    columns only (a face looks the same in any batch, as the KD cache needs); context_p = 0 changes nothing."""
    base = augment.AugConfig(rotation=0.0, shift=0.0, zoom=0.0, flip=False, brightness=0.0, contrast=0.0,
                             erase_p=0.0)
    ctx = replace(base, context_p=1.0)
    a = augment.sample_params(64, base, augment.epoch_generator(0, 0))
    b = augment.sample_params(64, ctx, augment.epoch_generator(0, 0))
    assert a.shape == (64, augment.N_PARAMS) and b.shape == (64, augment.N_PARAMS + augment.CONTEXT_COLS)
    assert torch.equal(b[:, :augment.N_PARAMS], a) and bool((b[:, augment.CTX] == 1).all())
    assert "context_p" not in base.to_dict() and ctx.to_dict()["context_p"] == 1.0
    for p in (a, b):
        p[:, augment.SCALE] = 0.5  # zoom out: the face fills the middle half of the view
    imgs = torch.from_numpy(_data(64)[0])
    plain, framed = augment.apply(imgs, a), augment.apply(imgs, b)
    mid, edge = (slice(None), 0, slice(14, 34), slice(14, 34)), (slice(None), 0, slice(0, 8), slice(None))
    torch.testing.assert_close(framed[mid], plain[mid])  # the face itself is untouched
    assert float((framed[edge] - plain[edge]).abs().mean()) > 10  # replicated border pixels replaced
    rows = framed[:, 0, 0:8, :].reshape(64, -1)
    assert float(rows.std(1).mean()) < 40 and float(rows.mean(1).std()) > 10  # smooth within a view, varied across
    one = augment.apply(imgs[5:6], b[5:6])
    torch.testing.assert_close(one[0], framed[5])
    half = augment.sample_params(4000, replace(ctx, context_p=0.5), augment.epoch_generator(0, 0))
    assert 0.45 < float(half[:, augment.CTX].mean()) < 0.55
    with pytest.raises(ValueError, match="context_p must be in"):
        replace(base, context_p=1.5)


def test_bf16_auto_is_resolved_per_host_when_the_config_is_built(monkeypatch: pytest.MonkeyPatch) -> None:
    from ferry import config as cfgio

    assert trainer.bf16_auto("cpu", ["avx2", "fma"]) is False
    assert trainer.bf16_auto("cpu", ["avx512f", "avx512_vnni"]) is False  # AVX-512 without bf16: emulated, slow
    assert trainer.bf16_auto("cpu", ["avx512f", "avx512_bf16"]) is True  # AVX512-BF16 without AMX: 2x (Zen 4)
    assert trainer.bf16_auto("cpu", ["avx512f", "amx_bf16"]) is True
    assert trainer.bf16_auto("cuda", ["avx2"]) is True
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert trainer.bf16_auto("auto", ["avx2"]) is True and trainer.bf16_auto("cpu", ["avx2"]) is False
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for amx in (False, True):
        monkeypatch.setattr(trainer, "bf16_pays", lambda amx=amx: amx)
        cfg = cfgio.from_dict(trainer.LoopConfig, cfgio.apply_overrides({}, ["bf16=auto"]))
        assert cfg.bf16 is amx  # a bool from here on: records, cache keys and autocast see what was resolved
        assert replace(cfg, lr=1e-4).bf16 is amx
    assert cfgio.from_dict(trainer.LoopConfig, {"bf16": True}).bf16 is True
    with pytest.raises(cfgio.ConfigError, match='true, false or "auto"'):
        cfgio.from_dict(trainer.LoopConfig, {"bf16": "yes"})


def test_resume_ignores_execution_only_settings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                 caplog: pytest.LogCaptureFixture) -> None:
    """A run started with bf16 on an AMX host resumes in fp32 with other threads elsewhere (same recipe); bf16 on a
    CPU without bf16 units says it is the slow choice there and how to switch it off."""
    x, y = _data()
    base = dict(epochs=2, batch_size=32, lr=3e-3, seed=0, patience=100)
    fp = {"config": {"loop": {**base, "bf16": True, "threads": 2}}}
    torch.manual_seed(0)
    monkeypatch.setattr(trainer, "bf16_pays", lambda: False)
    with caplog.at_level(logging.WARNING, logger=trainer.log.name):
        trainer.fit(registry.build("fer_vgg", widths=(4, 8), depth=1), x, y, x[:32], y[:32], Preprocess(),
                    trainer.LoopConfig(**base, bf16=True, threads=1), augment.AugConfig(), tmp_path,
                    fingerprint=fp, max_epochs_this_run=1)
    assert [r for r in caplog.records if "without bf16 units" in r.getMessage() and "loop.bf16=false" in r.getMessage()]
    caplog.clear()
    fp2 = {"config": {"loop": {**base, "bf16": False, "threads": 1}}}
    with caplog.at_level(logging.WARNING, logger=trainer.log.name):
        st = trainer.fit(registry.build("fer_vgg", widths=(4, 8), depth=1), x, y, x[:32], y[:32], Preprocess(),
                         trainer.LoopConfig(**base, bf16=False, threads=1), augment.AugConfig(), tmp_path,
                         fingerprint=fp2)
    assert st.epoch == 2 and len(st.history) == 2
    assert not [r for r in caplog.records if "without bf16 units" in r.getMessage()]
    fp3 = {"config": {"loop": {**base, "lr": 1e-3, "bf16": False, "threads": 1}}}  # a real change is refused
    with pytest.raises(trainer.ResumeError, match="belongs to another run"):
        trainer.fit(registry.build("fer_vgg", widths=(4, 8), depth=1), x, y, x[:32], y[:32], Preprocess(),
                    trainer.LoopConfig(**{**base, "lr": 1e-3}, threads=1), augment.AugConfig(), tmp_path,
                    fingerprint=fp3)



def test_a_state_saved_before_an_augmentation_existed_still_resumes(tmp_path: Path) -> None:
    """The committed crop-ablation state was saved before ``aug.context_p`` existed; a fingerprint that now carries
    ``context_p = 0.0`` (off) is the same run, one with the context switched on is not."""
    from dataclasses import asdict, replace

    x, y = _data()
    base = dict(epochs=2, batch_size=32, lr=3e-3, seed=0, patience=100)
    aug = augment.AugConfig(crop=0.9)
    old_aug = {k: v for k, v in asdict(aug).items() if k != "context_p"}  # as a config written before it existed
    assert "context_p" in asdict(aug) and aug.context_p == 0.0

    def run(aug_dict: dict, **kw):
        return trainer.fit(registry.build("fer_vgg", widths=(4, 8), depth=1), x, y, x[:32], y[:32], Preprocess(),
                           trainer.LoopConfig(**base, threads=1), aug, tmp_path,
                           fingerprint={"config": {"loop": base, "aug": aug_dict}, "data": "d"}, **kw)

    torch.manual_seed(0)
    run(old_aug, max_epochs_this_run=1)
    st = run(asdict(aug))  # today's config: context_p = 0.0 is there, and means the same run
    assert st.epoch == 2 and len(st.history) == 2
    with pytest.raises(trainer.ResumeError, match="belongs to another run"):
        run(asdict(replace(aug, context_p=1.0)))

# ------------------------------------------------------------------------ device selection (issue 20)
def test_device_auto_is_the_cpu_without_cuda_and_cuda_is_never_a_silent_fallback(monkeypatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert trainer.resolve_device("auto") == torch.device("cpu") == trainer.resolve_device("cpu")
    with pytest.raises(ValueError, match="sees no CUDA GPU"):
        trainer.resolve_device("cuda")
    with pytest.raises(ValueError, match="device must be one of"):
        trainer.LoopConfig(device="tpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setenv("LOCAL_RANK", "1")  # under torchrun each rank takes its own GPU
    assert trainer.resolve_device("auto") == torch.device("cuda", 1) == trainer.resolve_device("cuda")
    assert trainer.resolve_device("cpu") == torch.device("cpu")


def test_device_is_how_a_run_executes_not_what_it_computes() -> None:
    """A run started on a GPU resumes on the CPU (and back): device is not part of the resume fingerprint."""
    assert trainer._semantic({"loop": {"device": "cuda", "lr": 1.0, "bf16": True}}) == {"loop": {"lr": 1.0}}


@pytest.mark.parametrize("device, backend", [("cpu", "gloo"), ("cuda", "nccl")])
def test_torchrun_backend_follows_the_device(monkeypatch, device, backend) -> None:
    seen = []
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setattr(trainer.dist, "is_initialized", lambda: False)
    monkeypatch.setattr(trainer.dist, "init_process_group", lambda b: seen.append(b))
    trainer.init_distributed(torch.device(device))
    assert seen == [backend]


def test_cpu_fit_with_device_auto_is_the_cpu_path(tmp_path: Path, monkeypatch) -> None:
    """No GPU: device = "auto" trains exactly as "cpu" (same weights), and the model comes back on the CPU."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    x, y = _data()
    outs = []
    for dev in ("auto", "cpu"):
        torch.manual_seed(0)
        m = registry.build("fer_vgg", widths=(4, 8), depth=1)
        trainer.fit(m, x, y, x[:32], y[:32], Preprocess(), trainer.LoopConfig(epochs=1, batch_size=32, threads=1,
                    device=dev), augment.AugConfig(), tmp_path / dev, fingerprint={})
        assert next(m.parameters()).device.type == "cpu"
        outs.append(m.state_dict())
    for k in outs[0]:
        torch.testing.assert_close(outs[0][k], outs[1][k], rtol=0, atol=0, msg=k)


# ------------------------------------------------------------ training ingredients for the ablations (issue 20)
def _fit_with(work: Path, epochs: int, max_run: int | None = None, **loop):
    torch.manual_seed(0)
    model = registry.build("fer_vgg", widths=(4, 8), depth=1)
    x, y = _data()
    cfg = trainer.LoopConfig(**{**dict(epochs=epochs, batch_size=32, lr=3e-3, threads=1, seed=0, patience=100),
                                **loop})
    st = trainer.fit(model, x, y, x[:32], y[:32], Preprocess(), cfg, augment.AugConfig(), work,
                     fingerprint={"loop": {**loop}}, max_epochs_this_run=max_run)
    return model, st


@pytest.mark.parametrize("loop", [dict(mixup_alpha=1.0), dict(cutmix_alpha=1.0),
                                  dict(mixup_alpha=0.4, cutmix_alpha=1.0, mix_p=0.5),
                                  dict(optimizer="sgd", lr=0.01, momentum=0.9)],
                         ids=["mixup", "cutmix", "both", "sgd-nesterov"])
def test_mixing_and_sgd_runs_resume_exactly(tmp_path: Path, loop) -> None:
    """A mixed or SGD run stopped after epoch 1 and resumed ends bit-identical to the uninterrupted run (the
    mixing draws are seeded per epoch), and it trains: the weights move and the loss is finite."""
    full, st_full = _fit_with(tmp_path / "full", 2, **loop)
    _fit_with(tmp_path / "resumed", 2, max_run=1, **loop)
    resumed, st = _fit_with(tmp_path / "resumed", 2, **loop)
    assert st.epoch == 2 and all(np.isfinite(r["train_loss"]) for r in st.history)
    for (k, a), (_, b) in zip(full.state_dict().items(), resumed.state_dict().items()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=k)
    torch.manual_seed(0)
    fresh = registry.build("fer_vgg", widths=(4, 8), depth=1)
    assert any(not torch.equal(a, b) for a, b in zip(fresh.state_dict().values(), full.state_dict().values()))


def test_mix_batch_blends_or_pastes_and_reports_the_weight_it_used() -> None:
    x = torch.arange(4 * 1 * 8 * 8, dtype=torch.float32).reshape(4, 1, 8, 8)
    cfg = trainer.LoopConfig(mixup_alpha=1.0)
    out, perm, lam = trainer.mix_batch(x, cfg, torch.Generator().manual_seed(3))
    assert 0 < lam < 1 and sorted(perm.tolist()) == [0, 1, 2, 3]
    torch.testing.assert_close(out, lam * x + (1 - lam) * x[perm])
    out2, perm2, lam2 = trainer.mix_batch(x, cfg, torch.Generator().manual_seed(3))
    assert lam2 == lam and torch.equal(perm2, perm) and torch.equal(out2, out)  # reproducible from the stream
    cut = trainer.LoopConfig(cutmix_alpha=1.0)
    for seed in range(20):
        out, perm, lam = trainer.mix_batch(x, cut, torch.Generator().manual_seed(seed))
        kept = (out == x).float().mean().item()  # pixels of a face that were not pasted over
        moved = perm != torch.arange(4)
        if moved.all():  # every row got a partner: the share of its own pixels is lam exactly
            assert kept == pytest.approx(lam, abs=1e-6)
        assert 0 <= lam <= 1
    off = trainer.LoopConfig(mixup_alpha=1.0, mix_p=0.0)
    out, perm, lam = trainer.mix_batch(x, off, torch.Generator().manual_seed(0))
    assert lam == 1.0 and out is x and torch.equal(perm, torch.arange(4))


def test_sgd_is_nesterov_and_bad_mixing_values_are_refused() -> None:
    groups = [{"params": [torch.nn.Parameter(torch.zeros(2))], "weight_decay": 0.0}]
    opt = trainer.make_optimizer(groups, trainer.LoopConfig(optimizer="sgd", lr=0.01, momentum=0.9))
    assert isinstance(opt, torch.optim.SGD) and opt.defaults["nesterov"] and opt.defaults["momentum"] == 0.9
    assert isinstance(trainer.make_optimizer(groups, trainer.LoopConfig()), torch.optim.AdamW)
    for bad, frag in ((dict(mixup_alpha=float("nan")), "mixup_alpha"), (dict(cutmix_alpha=-1), "cutmix_alpha"),
                      (dict(mix_p=1.5), "mix_p"), (dict(momentum=1.0), "momentum"), (dict(optimizer="lamb"), "sgd")):
        with pytest.raises(ValueError, match=frag):
            trainer.LoopConfig(**bad)


def test_runs_from_before_the_new_settings_keep_their_fingerprint() -> None:
    """momentum under Adam and mixing settings with mixing off change nothing, so they are not in the fingerprint:
    a resume state written before they existed is still this run's."""
    from dataclasses import asdict
    old = {k: v for k, v in asdict(trainer.LoopConfig()).items()
           if k not in ("momentum", "mixup_alpha", "cutmix_alpha", "mix_p", "val_tta")}
    new = asdict(trainer.LoopConfig())
    assert trainer._semantic({"loop": new}) == trainer._semantic({"loop": old})
    sgd = asdict(trainer.LoopConfig(optimizer="sgd", mixup_alpha=0.2, val_tta="tencrop"))
    got = trainer._semantic({"loop": sgd})["loop"]
    assert "momentum" in got and "mixup_alpha" in got and got["val_tta"] == "tencrop"


def test_the_best_epoch_is_picked_under_the_validation_tta(tmp_path: Path, monkeypatch) -> None:
    """``loop.val_tta = "tencrop"``: each epoch's val_acc is the ten-crop accuracy on the validation slice (what a
    crop-trained teacher is tested with), computed by the robot's predictor; a bad mode is refused by name."""
    calls = []
    real = trainer.predict_logits

    def spy(*a, **k):
        calls.append(k.get("tta", "none"))
        return real(*a, **k)

    monkeypatch.setattr(trainer, "predict_logits", spy)
    torch.manual_seed(0)
    model = registry.build("fer_vgg", widths=(4, 8), depth=1)
    x, y = _data()
    cfg = trainer.LoopConfig(epochs=2, batch_size=32, lr=3e-3, threads=1, patience=100, val_tta="tencrop")
    st = trainer.fit(model, x, y, x[:48], y[:48], Preprocess(), cfg, augment.AugConfig(), tmp_path / "w",
                     fingerprint={"t": 1})
    assert calls == ["tencrop", "tencrop"]
    want = float((real(model, x[:48], Preprocess(), tta="tencrop").argmax(1) == y[:48]).mean())
    assert st.history[-1]["val_acc"] == pytest.approx(want)  # the model is left with the last epoch's weights
    with pytest.raises(ValueError, match="val_tta must be one of"):
        trainer.LoopConfig(val_tta="fivecrop")


def test_crop_training_takes_random_crops_inside_the_face() -> None:
    cfg = augment.AugConfig(crop=0.9, rotation=0, flip=False, brightness=0, contrast=0, erase_p=0)
    p = augment.sample_params(2000, cfg, augment.epoch_generator(0, 0))
    assert torch.allclose(p[:, augment.SCALE], torch.full((2000,), 1 / 0.9))
    assert p[:, augment.TX].abs().max() <= 0.05 + 1e-6 and p[:, augment.TY].abs().max() <= 0.05 + 1e-6
    assert p[:, augment.TX].abs().max() > 0.045  # the whole range is used
    # the centre crop (no shift) is the central 90 % of the face resized back: a face with a dark 2-px frame and a
    # bright inside shows no frame at all
    img = torch.full((1, 48, 48), 200, dtype=torch.uint8)
    img[:, :2, :] = img[:, -2:, :] = img[:, :, :2] = img[:, :, -2:] = 0
    centre = p[:1].clone()
    centre[:, augment.TX] = centre[:, augment.TY] = 0
    assert augment.apply(img, centre).min() > 150 and augment.apply(img, p[:1] * 0 + augment.sample_params(
        1, augment.AugConfig(enabled=False), augment.epoch_generator(0, 0))).min() == 0
    assert "crop" not in augment.AugConfig().to_dict() and augment.AugConfig(crop=0.85).to_dict()["crop"] == 0.85
    with pytest.raises(ValueError, match="crop"):
        augment.AugConfig(crop=1.0)


def test_an_unfinished_state_is_recorded_beside_its_files(tmp_path: Path) -> None:
    """A committed resume state carries records naming it unfinished, its config, progress and host."""
    from models.artifact import Artifact

    x, y = _data()
    base = dict(epochs=3, batch_size=32, lr=3e-3, seed=0, patience=100, threads=1)
    fp = {"config": {"loop": base}, "data": "abc"}
    from models import checkpoint

    card = {"arch": "fer_vgg", "model_kwargs": {"widths": [4, 8], "depth": 1}, "num_classes": 7, "in_chans": 1,
            "preprocessing": Preprocess().to_dict()}
    trainer.fit(registry.build("fer_vgg", widths=(4, 8), depth=1), x, y, x[:32], y[:32], Preprocess(),
                trainer.LoopConfig(**base), augment.AugConfig(), tmp_path, fingerprint=fp, max_epochs_this_run=1,
                on_best=lambda m, st: checkpoint.save_model(tmp_path / "best.safetensors", m, card))
    paths = trainer.record_state(tmp_path, "tiny.run", "student", recipe="r.toml")
    assert sorted(p.name for p in paths) == ["best.safetensors.artifact.json", "resume.safetensors.artifact.json"]
    for p in paths:
        art = Artifact.load(p)  # verifies the file's sha256
        m = art.metrics
        assert art.name == "tiny.run" and art.stage == "student" and art.config == {"loop": {k: v for k, v in base.items() if k != "threads"}}  # execution keys dropped
        assert m["unfinished"] is True and m["recipe"] == "r.toml" and m["epochs_run"] == 1 and len(m["history"]) == 1
        assert m["data_hash"] == "abc" and m["hardware"]["cpu"]


def test_a_narrow_strided_1x1_conv_trains_contiguous_on_the_cpu_and_does_not_crash(tmp_path: Path) -> None:
    """oneDNN's channels-last backward of a strided 1x1 conv with fewer input channels than its ic block writes past
    its workspace (uxlfoundation/oneDNN#6035; torch 2.14.1 segfaults on a fer_resnet with an 8-channel stage, as
    this test's subprocess did before the guard): such a net trains contiguous on the CPU, any other channels-last."""
    narrow = registry.build("fer_resnet", widths=(8, 16), depth=1)
    assert trainer.nhwc_unsafe_convs(narrow) == ["blocks.1.short.0"]  # the stride-2 shortcut from 8 channels
    cpu = torch.device("cpu")
    assert trainer.train_memory_format(narrow, cpu) == torch.contiguous_format
    assert trainer.train_memory_format(narrow, torch.device("cuda")) == torch.channels_last  # a CPU (oneDNN) bug
    for safe in (registry.build("fer_resnet", widths=(16, 32), depth=1),
                 registry.build("fer_vgg", widths=(4, 8), depth=1)):  # no strided 1x1 conv below 16 channels
        assert trainer.nhwc_unsafe_convs(safe) == [] and trainer.train_memory_format(safe, cpu) == torch.channels_last

    # a real fit of the narrow net: in a subprocess, since without the guard it is a segfault, not an exception
    code = textwrap.dedent(f"""
        import logging, sys, numpy as np, torch
        sys.path.insert(0, {str(REPO)!r})
        logging.basicConfig(level=logging.WARNING)
        from ferry_robot.preprocess import Preprocess
        from models import registry
        from optimize import augment, trainer
        torch.manual_seed(0)
        model = registry.build("fer_resnet", widths=(8, 16), depth=1)
        rng = np.random.default_rng(0)
        y = rng.integers(0, 7, 64)
        x = rng.integers(0, 256, (64, 48, 48), dtype=np.uint8)
        cfg = trainer.LoopConfig(epochs=1, batch_size=16, lr=3e-3, threads=1, seed=0, patience=100)
        st = trainer.fit(model, x, y, x[:16], y[:16], Preprocess(), cfg, augment.AugConfig(), {str(tmp_path)!r},
                         fingerprint={{"t": 1}})
        assert st.epoch == 1 and np.isfinite(st.history[0]["train_loss"])
        w = model.blocks[0].conv2.weight  # 8x8x3x3: its NCHW and NHWC layouts differ (a 1x1 or 1-channel one's do not)
        assert w.is_contiguous() and not w.is_contiguous(memory_format=torch.channels_last)  # trained (and left) NCHW
        print("trained", st.history[0]["train_loss"])
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"rc {r.returncode}: {r.stdout[-1500:]}{r.stderr[-1500:]}"
    assert "trained" in r.stdout and "training in the contiguous memory format" in r.stderr
