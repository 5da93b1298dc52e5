"""Bit-reproducible augmentation rows, and carrying a cache of another host's rows over (optimize.rekey)."""

from __future__ import annotations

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
from models.artifact import Artifact, ArtifactError, record_path_for
from optimize import augment, kd, rekey
from optimize.kd import LogitCache, TeacherSignal

REPO = Path(__file__).resolve().parents[2]
FRAMING = "models/reference/yunet320.framing.json"


def test_exp_and_sqrt_exact_are_correctly_rounded() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.cat([(torch.rand(100_000, generator=g) * 2 - 1) * math.log(2.0),  # the rows' range
                   (torch.rand(20_000, generator=g) * 2 - 1) * 80])  # and float32's
    want = torch.tensor([math.exp(v) for v in x.double().tolist()], dtype=torch.float64).float()
    assert torch.equal(augment.exp_exact(x), want)
    s = torch.rand(100_000, generator=g) * 0.3
    assert torch.equal(augment.sqrt_exact(s), torch.tensor([math.sqrt(v) for v in s.double().tolist()]).float())
    with pytest.raises(ValueError, match="80"):
        augment.exp_exact(torch.tensor([100.0]))


def test_rows_are_the_same_bits_under_every_mkl_code_path() -> None:
    """torch.exp / torch.sqrt are MKL VML calls whose bits follow the CPU's code path (MKL_CBWR picks one); the
    rows must not (found: a cache built on an AVX2 EPYC did not verify on an AVX-512 Xeon)."""
    if not torch.backends.mkl.is_available():
        pytest.skip("torch without MKL: its exp and sqrt have no MKL code paths to compare")
    code = textwrap.dedent(f"""
        import hashlib
        from optimize import augment
        aug = augment.AugConfig(rotation=15, zoom=0.15, erase_p=0.5, framing={FRAMING!r}, framing_p=0.5,
                                context_p=1.0)
        for m in (augment.EXACT_MATH, augment.HOST_MATH):
            p = augment.sample_params(20000, aug, augment.epoch_generator(7919, 3), m)
            print(hashlib.sha256(p.numpy().tobytes()).hexdigest())
    """)
    hashes = []
    for mode in ("", "COMPATIBLE", "AVX2", "SSE4_2"):
        env = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"} | ({"MKL_CBWR": mode} if mode else {})
        out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env | {"PYTHONPATH": str(REPO)},
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr[-2000:]
        hashes.append(out.stdout.split())
    assert len({h[0] for h in hashes}) == 1, hashes  # the rows: one set of bits
    if len({h[1] for h in hashes}) == 1:  # the old rows did differ on the hosts we met; say so where they do not
        print("note: this host's MKL code paths agree on the old rows too")


def _teacher(tmp_path: Path, size: int = 48) -> Artifact:
    torch.manual_seed(0)
    m = registry.build("fer_vgg", widths=(4, 8), depth=1).eval()
    pre = Preprocess(size=(size, size))
    f = checkpoint.save_model(tmp_path / "t.safetensors", m, {
        "arch": "fer_vgg", "model_kwargs": {"widths": [4, 8], "depth": 1}, "num_classes": 7, "in_chans": 1,
        "preprocessing": pre.to_dict()})
    art = Artifact.create(name="t", stage="teacher", path=f, config={}, preprocessing=pre.to_dict())
    art.save()
    return art


AUG = augment.AugConfig(erase_p=1.0)  # every face erased: every row's box is checked


def _foreign(t: torch.Tensor) -> torch.Tensor:  # another CPU's exp: one ulp up everywhere
    return rekey._nudge(augment.exp_exact(t), 1)


FOREIGN = augment.RowMath(_foreign, augment.sqrt_exact)


def _build(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, math_: augment.RowMath, n: int = 64):
    t = _teacher(tmp_path)
    x = np.random.default_rng(0).integers(0, 256, (n, 48, 48), dtype=np.uint8)
    with monkeypatch.context() as mp:  # build the cache as a host with ``math_`` did
        mp.setattr(kd, "_params", lambda n, aug, seed, e: augment.sample_params(
            n, aug, augment.epoch_generator(seed + kd.SEED_OFFSET, e), math_))
        old = LogitCache.build(TeacherSignal.of([t]), x, AUG, 0, 2, tmp_path / "c")
        old_logits = [old.logits(e).clone() for e in range(2)]
    fresh = LogitCache.build(TeacherSignal.of([t]), x, AUG, 0, 2, tmp_path / "fresh")  # the new rows' logits
    return t, x, old_logits, fresh


def _recompute(t: Artifact, x: np.ndarray, calls: list):
    def fn(member_dir: Path, idx: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        calls.append(idx.tolist())
        return kd._Runner(t, "none").logits(x[idx.numpy()], rows)
    return fn


def test_rekey_keeps_the_logits_of_faces_that_stay_the_same_and_recomputes_the_rest(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    t, x, old_logits, fresh = _build(tmp_path, monkeypatch, FOREIGN)
    cache = LogitCache.open(TeacherSignal.of([t]), x, AUG, 0, 2, tmp_path / "c")
    assert len(cache.missing(remove=False)) == 2  # the other host's files do not verify here
    files = sorted((tmp_path / "c" / "members").glob("*/epoch_*.safetensors"))
    before = {f: f.read_bytes() for f in files}
    ulps = 1 << 16  # wide enough (~1e-3 of a side) that some faces' erased pixels may change
    assert all(r["status"] == "refused" for r in rekey.rekey(tmp_path / "c", ulps))  # those need a teacher
    dry = rekey.rekey(tmp_path / "c", ulps, _recompute(t, x, []), dry_run=True)
    assert [r["status"] for r in dry] == ["would-rekey"] * 2
    assert {f: f.read_bytes() for f in files} == before  # neither changed a byte
    calls: list = []
    res = rekey.rekey(tmp_path / "c", ulps, _recompute(t, x, calls))
    assert [r["status"] for r in res] == ["rekeyed"] * 2
    redone = [r["faces"] for r in res]
    assert calls == [f for f in redone if f] and 0 < sum(map(len, redone)) < 2 * len(x)
    assert cache.missing(remove=False) == []  # every file verifies against the reproducible rows
    for e in range(2):
        got, new_rows = cache.logits(e), cache.params(e)
        torch.testing.assert_close(got, fresh.logits(e), rtol=1e-5, atol=1e-6)  # as if built with the new rows
        keep = torch.ones(len(x), dtype=torch.bool)
        keep[redone[e]] = False
        assert torch.equal(got[keep], old_logits[e][keep])  # the kept faces' logits are the file's own bytes
        foreign = augment.sample_params(len(x), AUG, augment.epoch_generator(kd.SEED_OFFSET, e), FOREIGN)
        assert not torch.equal(foreign, new_rows)  # the rows did change ...
        src = torch.from_numpy(x)
        assert torch.equal(augment.apply(src, foreign)[keep], augment.apply(src, new_rows)[keep])  # ... not the faces
        rec = Artifact.load(files[e])  # the record matches the new file and says what was done
        assert rec.metrics["rows_sha256"] == kd._rows_hash(new_rows)
        assert rec.metrics["rekey"]["recomputed_faces"] == redone[e] and rec.metrics["rekey"]["ulps"] == ulps
    assert [r["status"] for r in rekey.rekey(tmp_path / "c", ulps)] == ["current"] * 2  # idempotent


def test_rekey_on_a_host_that_reproduces_the_old_rows_compares_them_exactly(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    t, x, _, fresh = _build(tmp_path, monkeypatch, FOREIGN)
    monkeypatch.setattr(augment, "HOST_MATH", FOREIGN)  # this host is the builder's kind
    f = sorted((tmp_path / "c" / "members").glob("*/epoch_0000.safetensors"))[0]
    res = rekey.rekey(tmp_path / "c", 4, _recompute(t, x, []))
    assert [r["status"] for r in res] == ["rekeyed"] * 2 and "reproduced" in res[0]["why"]
    torch.testing.assert_close(LogitCache.open(TeacherSignal.of([t]), x, AUG, 0, 2, tmp_path / "c").logits(0),
                               fresh.logits(0), rtol=1e-5, atol=1e-6)
    assert Artifact.load(f).metrics["rekey"]["from_rows_sha256"] != Artifact.load(f).metrics["rows_sha256"]


def test_rekey_refuses_a_file_that_does_not_match_its_record(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from safetensors.torch import load_file, save_file

    t, x, _, _ = _build(tmp_path, monkeypatch, FOREIGN)
    f = sorted((tmp_path / "c" / "members").glob("*/epoch_0001.safetensors"))[0]
    from safetensors import safe_open
    with safe_open(str(f), framework="pt") as fh:
        meta = fh.metadata()
    save_file({"logits": load_file(str(f))["logits"] + 1}, str(f), metadata=meta)  # logits changed, hashes kept
    res = {Path(r["file"]).name: r for r in rekey.rekey(tmp_path / "c", 4, _recompute(t, x, []))}
    assert res["epoch_0001.safetensors"]["status"] == "refused" and "record" in res["epoch_0001.safetensors"]["why"]
    assert res["epoch_0000.safetensors"]["status"] == "rekeyed"


def test_a_rekey_killed_between_the_file_and_its_record_is_finished_by_the_next_run(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    t, x, _, _ = _build(tmp_path, monkeypatch, FOREIGN)
    files = sorted((tmp_path / "c" / "members").glob("*/epoch_*.safetensors"))
    old_records = [record_path_for(f).read_bytes() for f in files]
    real = os.replace

    def killed_at_the_record(src, dst):  # the process dies after the file is in place, before its record is
        if str(src).endswith(".artifact.json.rekey"):
            raise KeyboardInterrupt
        real(src, dst)

    with monkeypatch.context() as mp:
        mp.setattr(rekey.os, "replace", killed_at_the_record)
        with pytest.raises(KeyboardInterrupt):
            rekey.rekey(tmp_path / "c", 4, _recompute(t, x, []))
    assert record_path_for(files[0]).read_bytes() == old_records[0]  # the old record, now stale ...
    with pytest.raises(ArtifactError, match="sha256"):
        Artifact.load(files[0])
    assert len(list((tmp_path / "c" / "members").glob("*/epoch_0000.safetensors.artifact.json.rekey"))) == 1  # pending
    dry = rekey.rekey(tmp_path / "c", 4, _recompute(t, x, []), dry_run=True)
    assert [r["status"] for r in dry] == ["would-finish", "would-rekey"]
    assert record_path_for(files[0]).read_bytes() == old_records[0]  # a dry run changes nothing
    res = rekey.rekey(tmp_path / "c", 4, _recompute(t, x, []))
    assert [r["status"] for r in res] == ["finished", "rekeyed"]
    for f in files:
        assert Artifact.load(f).metrics["rekey"]["ulps"] == 4  # each file and its record agree again
        assert not list(f.parent.glob("*.rekey"))  # nothing staged is left behind
    assert [r["status"] for r in rekey.rekey(tmp_path / "c", 4)] == ["current"] * 2
    # a stale record with nothing pending (e.g. copied over by hand) is refused, not taken as current
    record_path_for(files[1]).write_bytes(old_records[1])
    r = rekey.rekey(tmp_path / "c", 4)[1]
    assert r["status"] == "refused" and "under the new rows but" in r["why"]
    record_path_for(files[1]).unlink()  # no record at all (a cache from before records): current, the cache adds one
    assert rekey.rekey(tmp_path / "c", 4)[1]["status"] == "current"


def test_an_epochs_rows_are_hashed_once_for_all_its_member_files(monkeypatch: pytest.MonkeyPatch) -> None:
    rows = rekey.epoch_rows(32, AUG, 0, 0, 4)
    calls: list = []
    real = kd._rows_hash
    monkeypatch.setattr(kd, "_rows_hash", lambda t: calls.append(1) or real(t))
    assert [rows.new_hash, rows.host_hash] * 3 == [real(rows.new), real(rows.host)] * 3
    assert len(calls) == 2  # one each (the comparison calls the unpatched function)


def test_committed_cache_meta_describes_the_rows_it_was_rekeyed_to() -> None:
    """The committed release-chain cache is carried over: each file's record names the old rows and the check."""
    files = sorted((REPO / "models/reference/logits/members").glob("*/epoch_*.safetensors"))
    assert files
    for f in files[:6]:
        rec = json.loads((f.parent / (f.name + ".artifact.json")).read_text())
        info = rec["metrics"]["rekey"]
        assert info["from_rows_sha256"] != rec["metrics"]["rows_sha256"] and info["ulps"] >= 1
