from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from ferry_robot.preprocess import Preprocess
from models import checkpoint, registry
from models.artifact import Artifact
from optimize import augment, trainer
from optimize.kd import CacheMismatch, LogitCache, TeacherSignal, kd_loss

REPO = Path(__file__).resolve().parents[2]


def test_kd_loss_against_hand_values() -> None:
    s = torch.tensor([[1.0, 0.0, -1.0]])
    t = torch.tensor([[0.0, 1.0, 0.0]])
    y = torch.tensor([0])
    T, alpha = 2.0, 0.7
    ps = np.exp(np.array([0.5, 0.0, -0.5])) / np.exp(np.array([0.5, 0.0, -0.5])).sum()
    pt = np.exp(np.array([0.0, 0.5, 0.0])) / np.exp(np.array([0.0, 0.5, 0.0])).sum()
    kl = float(np.sum(pt * np.log(pt / ps)))
    ce = -math.log(math.exp(1) / (math.exp(1) + 1 + math.exp(-1)))
    expected = alpha * T * T * kl + (1 - alpha) * ce
    assert kd_loss(s, t, y, T, alpha).item() == pytest.approx(expected, rel=1e-6)
    assert kd_loss(t, t, y, T, 1.0).item() == pytest.approx(0.0, abs=1e-7)  # same logits: no soft loss


def _teacher(tmp_path: Path, name: str = "t", seed: int = 0, size: int = 48) -> Artifact:
    torch.manual_seed(seed)
    m = registry.build("fer_vgg", widths=(4, 8), depth=1).eval()
    pre = Preprocess(size=(size, size))
    f = checkpoint.save_model(tmp_path / f"{name}.safetensors", m, {
        "arch": "fer_vgg", "model_kwargs": {"widths": [4, 8], "depth": 1}, "num_classes": 7, "in_chans": 1,
        "preprocessing": pre.to_dict()})
    art = Artifact.create(name=name, stage="teacher", path=f, config={}, preprocessing=pre.to_dict())
    art.save()
    return art


def _images(n: int = 40) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (n, 48, 48), dtype=np.uint8)


def _cache(teachers, x, cache_dir, epochs=1, tta="none", merge="logit", weights=None, **kw) -> LogitCache:
    sig = TeacherSignal.of(teachers, tta, merge)
    if weights is not None:
        sig = dataclasses.replace(sig, weights=tuple(weights))
    return LogitCache.build(sig, x, augment.AugConfig(), 0, epochs, cache_dir, **kw)


def test_cached_logits_equal_the_teachers_on_the_same_augmented_input(tmp_path: Path) -> None:
    t = _teacher(tmp_path)
    x = _images()
    cache = _cache([t], x, tmp_path / "c", epochs=2)
    model, card = checkpoint.load_model(t.path)
    pre = Preprocess.from_dict(card["preprocessing"])
    for epoch in (0, 1, 3):  # epoch 3 cycles back to cached epoch 1
        p = cache.params(epoch)
        idx = torch.tensor([0, 5, 39])
        with torch.no_grad():
            direct = model(trainer.to_input(augment.apply(torch.from_numpy(x[idx.numpy()]), p[idx]), pre))
        torch.testing.assert_close(cache.logits(epoch)[idx], direct, rtol=1e-4, atol=1e-5)
    assert not torch.equal(cache.params(0), cache.params(1))
    # reopening finds the same files without recomputing; asking for more epochs adds only the new ones
    again = _cache([t], x, tmp_path / "c", epochs=3)
    assert again.roots == cache.roots
    assert sorted(f.name for f in Path(cache.roots[0]).glob("epoch_*.safetensors")) == [
        "epoch_0000.safetensors", "epoch_0001.safetensors", "epoch_0002.safetensors"]
    for e in range(3):  # each file has its lineage record: the member that made it
        assert Artifact.load(Path(cache.roots[0]) / f"epoch_{e:04d}.safetensors").parent_sha256 == t.sha256


def test_flip_tta_cache_is_the_mean_over_the_augmented_face_and_its_mirror(tmp_path: Path) -> None:
    t = _teacher(tmp_path)
    x = _images(12)
    plain = _cache([t], x, tmp_path / "c")
    flip = _cache([t], x, tmp_path / "c", tta="flip")
    assert flip.roots != plain.roots and flip.members[0].meta["tta"] == "flip"
    model, card = checkpoint.load_model(t.path)
    pre = Preprocess.from_dict(card["preprocessing"])
    p = flip.params(0)
    with torch.no_grad():
        aug = augment.apply(torch.from_numpy(x), p).numpy()[:, 0]  # augmented pixels (N, 48, 48)
        mirrored = np.ascontiguousarray(aug[:, :, ::-1])
        hand = 0.5 * (model(torch.from_numpy(pre.normalize(aug))) + model(torch.from_numpy(pre.normalize(mirrored))))
    torch.testing.assert_close(flip.logits(0), hand, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(flip.logits(0), plain.logits(0))


def test_tencrop_cache_runs_the_robots_ten_views_on_the_augmented_face(tmp_path: Path) -> None:
    from ferry_robot import tta as tta_mod

    t = _teacher(tmp_path)
    x = _images(6)
    ten = _cache([t], x, tmp_path / "c", tta="tencrop")
    model, card = checkpoint.load_model(t.path)
    pre = Preprocess.from_dict(card["preprocessing"])
    aug = augment.apply(torch.from_numpy(x), ten.params(0)).numpy()[:, 0]
    v = tta_mod.views(aug, "tencrop")  # (10, N, 48, 48) float pixels
    with torch.no_grad():
        per_view = torch.stack([model(torch.from_numpy(pre.normalize(np.ascontiguousarray(v[k])))) for k in range(10)])
    torch.testing.assert_close(ten.logits(0), per_view.mean(0), rtol=1e-4, atol=1e-5)


def test_ensemble_signal_merges_weighted_logits_or_probabilities(tmp_path: Path) -> None:
    a, b = _teacher(tmp_path, "a", 0), _teacher(tmp_path, "b", 1)
    x = _images(8)
    la, lb = _cache([a], x, tmp_path / "c").logits(0), _cache([b], x, tmp_path / "c").logits(0)
    mean = _cache([a, b], x, tmp_path / "c")
    torch.testing.assert_close(mean.logits(0), (la + lb) / 2, rtol=1e-5, atol=1e-6)
    w = _cache([a, b], x, tmp_path / "c", merge="logit", weights=[3, 1])
    torch.testing.assert_close(w.logits(0), 0.75 * la + 0.25 * lb, rtol=1e-5, atol=1e-6)
    prob = _cache([a, b], x, tmp_path / "c", merge="prob", weights=[3, 1])
    hand = torch.log(0.75 * torch.softmax(la, 1) + 0.25 * torch.softmax(lb, 1))
    torch.testing.assert_close(prob.logits(0), hand, rtol=1e-5, atol=1e-5)
    assert prob.roots == mean.roots == w.roots  # one file per member: every weighting and merge reads it


def test_tampered_or_foreign_cache_files_are_recomputed_not_trusted(tmp_path: Path) -> None:
    from safetensors import safe_open
    from safetensors.torch import save_file

    from optimize import kd

    t = _teacher(tmp_path)
    x = _images(8)
    built = _cache([t], x, tmp_path / "c")
    good = built.logits(0).clone()
    f = Path(built.roots[0]) / "epoch_0000.safetensors"
    with safe_open(str(f), framework="pt") as fh:  # the file holds the logits alone, with its rows' hash
        assert list(fh.keys()) == ["logits"] and fh.metadata()["params_sha256"] == kd._rows_hash(built.params(0))
    rows = kd._rows_hash(built.params(0))
    other_rows = kd._rows_hash(built.params(0) + 1)
    for tampered in ({"params_sha256": rows, "sha256": "0" * 64},  # logits changed under the content hash
                     {"params_sha256": other_rows, "sha256": kd._content_hash(built.params(0), good)}):  # other rows
        save_file({"logits": good if tampered["params_sha256"] == other_rows else torch.zeros(8, 7)}, str(f),
                  metadata=tampered)
        with pytest.raises(CacheMismatch, match="rerun"):  # a reader that finds the file tampered refuses it
            LogitCache(TeacherSignal.of([t]), built.members, 8, augment.AugConfig(), 0, 1).logits(0)
        assert not f.exists()  # the rejected file is gone, so the next build recomputes it
        torch.testing.assert_close(_cache([t], x, tmp_path / "c").logits(0), good)
    f.write_bytes(b"not a safetensors file")
    torch.testing.assert_close(_cache([t], x, tmp_path / "c").logits(0), good)


def test_cache_meta_of_another_run_is_refused(tmp_path: Path) -> None:
    from optimize.kd import MemberLogits

    t = _teacher(tmp_path)
    meta = MemberLogits.describe(t, "none", "h", 8, augment.AugConfig(), 0, "torch", False)
    ml = MemberLogits.open(tmp_path / "c", meta)
    (ml.root / "meta.json").write_text(json.dumps({**meta, "seed": 5}))
    with pytest.raises(CacheMismatch, match="seed"):
        MemberLogits.open(tmp_path / "c", meta)


def test_onnx_runner_matches_torch_within_tolerance(tmp_path: Path) -> None:
    from optimize.kd import parity

    t = _teacher(tmp_path)
    r = parity(TeacherSignal.of([t], "flip"), _images(16), "onnx", False, augment.AugConfig(), work_dir=tmp_path / "o")
    assert r["members"][0]["max_abs"] < 1e-3 and r["members"][0]["top1_agreement"] == 1.0
    onnx = _cache([t], _images(16), tmp_path / "c", tta="flip", runner="onnx")
    torch_ = _cache([t], _images(16), tmp_path / "c", tta="flip")
    assert onnx.roots != torch_.roots  # a runner's logits are its own cache
    torch.testing.assert_close(onnx.logits(0), torch_.logits(0), rtol=1e-3, atol=1e-4)


def test_gpu_teacher_logits_get_their_own_cache_files(tmp_path: Path) -> None:
    """Logits run on a GPU are not bit-equal to the CPU's, so a cache built there is keyed apart; ONNX Runtime
    (CPU only) and the CPU torch runner keep the keys they had."""
    from optimize.kd import MemberLogits

    t = _teacher(tmp_path, "a", 0)
    aug = augment.AugConfig()

    def name(runner: str, bf16: bool, dev: str) -> str:
        return MemberLogits.describe(t, "flip", "h", 3, aug, 0, runner, bf16, dev)["runner"]

    assert name("torch", False, "cpu") == "torch-fp32" and name("torch", True, "cpu") == "torch-bf16"
    assert name("torch", False, "cuda:0") == "torch-fp32@cuda" and name("torch", True, "cuda") == "torch-bf16@cuda"
    assert name("onnx", False, "cuda") == "onnx-fp32"


def test_ensemble_card_is_a_teacher_and_its_members_are_verified(tmp_path: Path) -> None:
    from ferry.io import sha256_file
    from optimize.kd import TeacherError

    a, b = _teacher(tmp_path, "a", 0), _teacher(tmp_path, "b", 1)
    card = tmp_path / "ab.ensemble.json"
    members = [{"path": p.path.name, "sha256": sha256_file(p.path)} for p in (a, b)]
    card.write_text(json.dumps({"kind": "ensemble", "members": members, "weights": [0.7, 0.3], "tta": "flip"}))
    sig = TeacherSignal.from_card(card)
    assert sig.tta == ("flip", "flip") and sig.weights == (0.7, 0.3) and sig.merge == "prob"
    assert TeacherSignal.from_card(card, tta="none").tta == ("none", "none")
    for bad, why in ((dict(weights=[float("nan"), 1]), "finite"), (dict(weights=[-1, 1]), ">= 0"),
                     (dict(weights=[0, 0]), "all be 0"), (dict(tta="fivecrop"), "fivecrop"),
                     (dict(members=[{"path": "a.safetensors"}] * 2), "sha256"),
                     (dict(members=["a.safetensors", "b.safetensors"]), r"members must be a list of \{path, sha256\}"),
                     (dict(members=[{"path": "a.safetensors", "sha256": 7}] * 2), "64 hex digits")):
        card.write_text(json.dumps({"kind": "ensemble", "members": members, "weights": [0.7, 0.3], "tta": "flip",
                                    **bad}))
        with pytest.raises(TeacherError, match=why):
            TeacherSignal.from_card(card)
    card.write_text(json.dumps({"members": members, "weights": [1, 1], "tta": "none"}))
    a.path.write_bytes(a.path.read_bytes() + b" ")
    with pytest.raises(TeacherError, match="has changed"):
        TeacherSignal.from_card(card)


@pytest.mark.parametrize("kind", ["member is a FIFO", "member is a /dev/zero link", "card is a FIFO"])
def test_a_card_or_member_that_is_not_a_regular_file_is_refused_at_once(tmp_path: Path, kind: str) -> None:
    """Hashing a FIFO member blocked forever and a /dev/zero member read without end; both are refused before any
    byte is read, as is a card that is a FIFO."""
    import os

    from optimize.kd import TeacherError

    special = tmp_path / "m.safetensors"
    os.symlink("/dev/zero", special) if "zero" in kind else os.mkfifo(special)
    card = tmp_path / "x.ensemble.json"
    if kind == "card is a FIFO":
        special.unlink()
        os.mkfifo(card)
    else:
        card.write_text(json.dumps({"members": [{"path": special.name, "sha256": "0" * 64}], "weights": [1],
                                    "tta": "none"}))
    with pytest.raises(TeacherError, match="not a regular file"):
        TeacherSignal.from_card(card)


@pytest.mark.slow
def test_distill_stage_end_to_end_on_the_embedded_default(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Cached KD produces a student artifact whose lineage names the teacher."""
    from ferry import synthetic
    from ferry.splits import DataConfig, prepare
    from optimize.distill import DistillConfig, distill
    from optimize.teacher import ModelConfig

    root = synthetic.generate(tmp_path / "embedded", train_per_class=12, test_per_class=4)
    t = _teacher(tmp_path)
    cfg = DistillConfig(name="s", student=ModelConfig(arch="fer_vgg", model_kwargs={"widths": [4, 8], "depth": 1}),
                        cache_dir=str(tmp_path / "cache"), data=DataConfig(source=str(root), val_fraction=0.2),
                        loop=trainer.LoopConfig(epochs=2, batch_size=16, threads=1))
    art = distill(t, cfg, tmp_path / "out")
    assert art.stage == "student" and art.parent_sha256 == t.sha256
    assert art.metrics["test"]["n"] == 28 and 0 <= art.metrics["test"]["accuracy"] <= 1
    assert Artifact.load(art.path).lineage[-1]["name"] == "t"
    assert len(list((tmp_path / "cache").glob("members/*/epoch_*.safetensors"))) == 2
    assert art.metrics["cache"]["teacher"]["members"][0]["sha256"] == t.sha256


_DDP = textwrap.dedent("""
    import json, os, sys, numpy as np, torch
    from ferry_robot.preprocess import Preprocess
    from models import registry
    from optimize import augment, trainer
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    y = rng.integers(0, 7, 64); x = rng.integers(0, 256, (64, 48, 48), dtype=np.uint8)
    m = registry.build("fer_vgg", widths=(4, 8), depth=1)
    st = trainer.fit(m, x, y, x[:16], y[:16], Preprocess(), trainer.LoopConfig(epochs=2, batch_size=16,
                     threads=1), augment.AugConfig(), sys.argv[1], fingerprint={})
    w = sum(float(p.sum()) for p in m.parameters())
    rank = torch.distributed.get_rank()
    # one file per rank: two processes printing to one pipe can lose or merge lines
    with open(os.path.join(sys.argv[1], "result_%d.json" % rank), "w") as f:
        json.dump({"rank": rank, "epoch": st.epoch, "loss": st.history[-1]["train_loss"], "wsum": w}, f)
""")


def _torchrun2(tmp_path: Path, code: str, *args: str) -> subprocess.CompletedProcess:
    """Run ``code`` as a script under ``torchrun --nproc_per_node 2`` on a free loopback port."""
    import socket

    script = tmp_path / "torchrun_script.py"
    script.write_text(code)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                           "--master_addr", "127.0.0.1", "--master_port", str(port), str(script), *args],
                          env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_ddp_with_two_processes(tmp_path: Path) -> None:
    out = _torchrun2(tmp_path, _DDP, str(tmp_path / "w"))
    assert out.returncode == 0, out.stderr[-3000:]
    rows = [json.loads(f.read_text()) for f in sorted((tmp_path / "w").glob("result_*.json"))]
    assert sorted(r["rank"] for r in rows) == [0, 1]
    assert all(r["epoch"] == 2 for r in rows)
    r0 = next(r for r in rows if r["rank"] == 0)
    assert math.isfinite(r0["loss"])
    assert rows[0]["wsum"] == pytest.approx(rows[1]["wsum"], rel=1e-6)  # DDP keeps replicas identical


_SHARDED = textwrap.dedent("""
    import sys, numpy as np, torch
    from pathlib import Path
    from models.artifact import Artifact
    from optimize import augment, trainer
    from optimize.kd import LogitCache, TeacherSignal
    trainer.init_distributed()
    x = np.random.default_rng(0).integers(0, 256, (37, 48, 48), dtype=np.uint8)  # 37: shards of unequal size
    LogitCache.build(TeacherSignal.of([Artifact.load(sys.argv[1])], "flip"), x, augment.AugConfig(), 0, 2,
                     Path(sys.argv[2]))
""")


@pytest.mark.slow
def test_cache_sharded_over_two_processes_equals_the_single_process_cache(tmp_path: Path) -> None:
    t = _teacher(tmp_path)
    out = _torchrun2(tmp_path, _SHARDED, str(t.path), str(tmp_path / "sharded"))
    assert out.returncode == 0, out.stderr[-3000:]
    single = _cache([t], np.random.default_rng(0).integers(0, 256, (37, 48, 48), dtype=np.uint8),
                    tmp_path / "single", epochs=2, tta="flip")
    sharded = LogitCache.build(TeacherSignal.of([t], "flip"), np.random.default_rng(0).integers(
        0, 256, (37, 48, 48), dtype=np.uint8), augment.AugConfig(), 0, 2, tmp_path / "sharded")
    root = Path(sharded.roots[0])
    assert sorted(f.name for f in root.iterdir()) == [
        "epoch_0000.safetensors", "epoch_0000.safetensors.artifact.json", "epoch_0001.safetensors",
        "epoch_0001.safetensors.artifact.json", "meta.json"]  # the shards were joined and removed
    for e in (0, 1):
        torch.testing.assert_close(sharded.logits(e), single.logits(e), rtol=1e-5, atol=1e-5)
        assert torch.equal(sharded.params(e), single.params(e))


@pytest.mark.slow
def test_one_cache_serves_students_of_every_input_size(tmp_path: Path) -> None:
    """The cache is keyed on the source faces: a 64-px student reads the files a 48-px student's run built."""
    from ferry import synthetic
    from ferry.splits import DataConfig
    from optimize.distill import DistillConfig, distill
    from optimize.teacher import ModelConfig

    root = synthetic.generate(tmp_path / "embedded", train_per_class=10, test_per_class=3)
    t = _teacher(tmp_path)
    runs = []
    for size in (48, 64):
        cfg = DistillConfig(name=f"s{size}", student=ModelConfig(arch="fer_vgg", input_size=size, model_kwargs={
            "widths": [4, 8], "depth": 1}), cache_dir=str(tmp_path / "cache"), teacher_tta="flip",
            data=DataConfig(source=str(root), val_fraction=0.2), loop=trainer.LoopConfig(epochs=1, batch_size=16,
                                                                                        threads=1))
        runs.append(distill(t, cfg, tmp_path / f"out{size}"))
    assert runs[0].metrics["cache"]["roots"] == runs[1].metrics["cache"]["roots"]
    assert len(list((tmp_path / "cache").glob("members/*/epoch_*.safetensors"))) == 1
    assert runs[1].preprocessing["size"] == [64, 64]


def test_cache_first_starts_the_kd_epochs_at_that_cached_epoch(tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """[distill] cache_first = k: KD epoch e reads cached epoch (k + e) mod cache_epochs, so a student started from a
    checkpoint distilled over cached epochs 0..k-1 sees the fresh ones first; the record says where it started."""
    from ferry import synthetic
    from ferry.splits import DataConfig
    from optimize.distill import DistillConfig, distill
    from optimize.teacher import ModelConfig

    root = synthetic.generate(tmp_path / "embedded", train_per_class=10, test_per_class=3)
    t = _teacher(tmp_path)
    read: list[int] = []
    get = LogitCache._get

    def spy(self: LogitCache, epoch: int) -> tuple[torch.Tensor, torch.Tensor]:
        e = epoch % self.epochs
        if not read or read[-1] != e:
            read.append(e)
        return get(self, epoch)

    monkeypatch.setattr(LogitCache, "_get", spy)
    cfg = DistillConfig(name="s", student=ModelConfig(arch="fer_vgg", model_kwargs={"widths": [4, 8], "depth": 1}),
                        cache_dir=str(tmp_path / "cache"), cache_epochs=3, cache_first=2,
                        data=DataConfig(source=str(root), val_fraction=0.2),
                        loop=trainer.LoopConfig(epochs=2, batch_size=16, threads=1))
    art = distill(t, cfg, tmp_path / "out")
    assert read == [2, 0]  # epochs 0 and 1 of the run: cached epochs 2, then 0 (cycled)
    assert art.metrics["cache"]["first"] == 2 and art.metrics["cache"]["epochs"] == 3
    assert len(list((tmp_path / "cache").glob("members/*/epoch_*.safetensors"))) == 3
    with pytest.raises(ValueError, match="cache_first must be below the cached epochs"):
        DistillConfig(cache_epochs=3, cache_first=3)


@pytest.mark.slow
def test_an_init_checkpoint_runs_at_the_students_input_size_when_one_is_set(tmp_path: Path) -> None:
    """[student] input_size resizes a started net's input (0 keeps the checkpoint's own); the record, its MACs and
    the saved card all carry the size the student was trained at, so export and the robot feed it that size."""
    from ferry import synthetic
    from ferry.splits import DataConfig
    from optimize.distill import DistillConfig, distill
    from optimize.teacher import ModelConfig

    root = synthetic.generate(tmp_path / "embedded", train_per_class=10, test_per_class=3)
    t = _teacher(tmp_path)
    out = {}
    for size in (0, 40):
        cfg = DistillConfig(name=f"s{size}", init_checkpoint=str(t.path), cache_dir=str(tmp_path / "cache"),
                            student=ModelConfig(arch="fer_vgg", input_size=size),
                            data=DataConfig(source=str(root), val_fraction=0.2),
                            loop=trainer.LoopConfig(epochs=1, batch_size=16, threads=1))
        out[size] = distill(t, cfg, tmp_path / f"out{size}")
    assert out[0].preprocessing["size"] == [48, 48] and out[40].preprocessing["size"] == [40, 40]
    _, card = checkpoint.load_model(out[40].path)
    assert card["preprocessing"]["size"] == [40, 40]
    macs48 = registry.count_macs(checkpoint.load_model(t.path)[0], (1, 1, 48, 48))
    assert out[0].metrics["macs"] == macs48
    assert out[40].metrics["macs"] == registry.count_macs(checkpoint.load_model(t.path)[0], (1, 1, 40, 40)) < macs48
    assert out[0].metrics["cache"]["roots"] == out[40].metrics["cache"]["roots"]  # one cache for both sizes


@pytest.mark.slow
def test_committed_teacher_logits_verify_as_the_context_recipes_cache(fer2013_dir: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """models/reference/logits is the context recipes' teacher cache: every committed file verifies against the
    faces, augmentation rows and members those recipes use today, so a change to any of them fails here instead of
    silently costing a fresh machine hours of teacher inference."""
    from ferry.splits import prepare_source
    from pipeline import run as pipeline

    monkeypatch.chdir(REPO)
    files = sorted((REPO / "models/reference/logits/members").glob("*/epoch_*.safetensors"))
    assert len(files) >= 3, "the committed cache holds at least one epoch of each member"
    names = ("fer2013_ens_context", "fer2013_ens_context_long", "fer2013_ens_context_fast",
             "fer2013_ens_context_prunekd", "fer2013_ens_context_resnet", "fer2013_ens_context_w48p20",
             "fer2013_ens_context60_fast", "fer2013_ens_context60_fast_kd",
             "fer2013_ens_context60_fast90_kd", "fer2013_ens_context60_fast90_kd_fresh")  # every student of it
    recipes = [pipeline.load_recipe(REPO / "recipes" / f"{n}.toml").with_data(str(fer2013_dir)) for n in names]
    d = recipes[1].distill
    for r in recipes:  # one cache for the release chain: same faces, augmentation, seed, teacher, TTA and runner
        assert r.distill.cache_dir == "models/reference/logits"
        assert r.teacher_checkpoint == recipes[1].teacher_checkpoint
        assert (r.distill.data, r.distill.aug, r.distill.loop.seed, r.distill.teacher_tta, r.distill.cache_runner) \
            == (d.data, d.aug, d.loop.seed, d.teacher_tta, d.cache_runner)
    assert all(r.prune.cache_dir == "models/reference/logits" for r in recipes if "prune" in r.stages)
    signal = TeacherSignal.from_card(recipes[1].teacher_checkpoint, d.teacher_tta, d.merge)
    epochs = max(r.distill.cache_epochs for r in recipes)  # the most any of them reads (the fresh-views recipe's 40)
    cache = LogitCache.open(signal, prepare_source(d.data).train_x, d.aug, d.loop.seed, epochs,
                            Path(d.cache_dir), d.cache_runner, d.loop.bf16)
    assert {f.parent.name for f in files} <= {Path(r).name for r in cache.roots}  # no stale member folder
    missing = cache.missing(remove=False)
    assert len(signal.members) * epochs - len(missing) == len(files)  # every committed file verifies
    assert all((REPO / f).is_file() for f in files)  # the check removed nothing
    members = {Path(r).name: m for r, m in zip(cache.roots, signal.members)}
    for f in files:  # each file's lineage: its record names the member that made it and hashes the file
        rec = Artifact.load(f)
        assert rec.stage == "teacher_logits" and rec.parent_sha256 == members[f.parent.name].sha256
        assert rec.config["epoch"] == int(f.stem.split("_")[1])
