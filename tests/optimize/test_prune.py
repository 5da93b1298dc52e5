"""Prune stage: DepGraph pruning shrinks the model, the classifier keeps 7 outputs, KD recovery runs through the
distill stage's logit cache, and the result reloads without pickles through models.checkpoint, which replays its
pruning history (models/ never imports optimize/)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open

from ferry import config as cfgio
from models import checkpoint, registry
from models.artifact import Artifact
from optimize import prune as P
from optimize.trainer import LoopConfig
from compress_helpers import PRE, prepared, tiny_artifact


@pytest.fixture(scope="module")
def data():
    return prepared()


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    return tiny_artifact(tmp_path_factory.mktemp("src"), widths=(16, 32), depth=2, steps=30)


def _cfg(**kw) -> P.PruneConfig:
    base = dict(ratio=0.5, round_to=4, steps=2, recovery_epochs=1,
                loop=LoopConfig(epochs=1, batch_size=32, lr=5e-4, warmup_epochs=0.1, patience=100))
    base.update(kw)
    return P.PruneConfig(**base)


def test_config_lists_every_problem():
    with pytest.raises(ValueError) as e:
        P.PruneConfig(ratio=1.5, importance="l1", round_to=0, steps=0)
    msg = str(e.value)
    for part in ("ratio", "importance", "round_to", "steps"):
        assert part in msg


def test_config_from_toml_rejects_unknown_keys():
    with pytest.raises(cfgio.ConfigError, match="ratoi"):
        cfgio.from_dict(P.PruneConfig, {"ratoi": 0.3})
    cfg = cfgio.from_dict(P.PruneConfig, {"ratio": 0.3, "loop": {"lr": 1e-4}})
    assert cfg.ratio == 0.3 and cfg.loop.lr == 1e-4


def test_prune_kd_shrinks_reloads_and_resumes(tmp_path, data, src):
    model0, _ = checkpoint.load_model(src.path)
    p0 = registry.count_params(model0)
    cfg = _cfg(cache_dir=str(tmp_path / "logits"))
    art = P.prune(src, cfg, tmp_path / "pruned", prepared=data)

    assert art.stage == "pruned" and art.parent_sha256 == src.sha256
    m = art.metrics
    assert m["params"] < 0.45 * p0, (m["params"], p0)  # half the channels → about a quarter of the weights
    assert m["macs"] < m["macs_parent"]
    assert m["kd_teacher"]["sha256"] == src.sha256  # recovered by KD from the unpruned model
    assert list((tmp_path / "logits").rglob("epoch_*.safetensors")), "KD must go through the logit cache"
    # every conv width is a multiple of round_to; the classifier still has 7 outputs
    widths = m["widths"]
    assert all(w % 4 == 0 for k, w in widths.items() if k != "head") and widths["head"] == 7
    assert widths["features.0.0"] == 8 and widths["features.4.0"] == 16

    # reload without pickles: plain safetensors + card with a JSON pruning history
    with safe_open(str(art.path), framework="pt") as f:
        card = json.loads(f.metadata()[checkpoint.CARD_KEY])
    assert card["pruning"]["history"] and card["pruning"]["widths"] == widths
    model, _ = checkpoint.load_model(art.path)
    assert registry.count_params(model) == m["params"]
    x = torch.from_numpy(PRE.normalize(data.test_x[:5]))
    with torch.no_grad():
        out = model(x)
    assert out.shape == (5, 7) and torch.isfinite(out).all()
    assert 0.0 <= m["agreement_with_parent"] <= 1.0 and m["test"]["n"] == len(data.test_y)
    assert m["reload_max_abs_diff"] < 1e-4
    assert Artifact.load(art.path).sha256 == art.sha256

    # rerun: both steps are checkpointed, so nothing is pruned twice and the widths are the same
    again = P.prune(src, cfg, tmp_path / "pruned", prepared=data)
    assert again.metrics["widths"] == widths
    # ... but a changed recipe never silently continues the old run's steps
    with pytest.raises(P.PruneError, match="another run"):
        P.prune(src, _cfg(ratio=0.25, cache_dir=str(tmp_path / "logits")), tmp_path / "pruned", prepared=data)


def test_prune_taylor_without_recovery(tmp_path, data, src):
    art = P.prune(src, _cfg(importance="taylor", steps=1, recovery_epochs=0), tmp_path / "out", prepared=data)
    assert art.metrics["widths"]["features.0.0"] == 8
    assert art.metrics["kd_teacher"] is None
    model, card = checkpoint.load_model(art.path)
    assert card["pruning"]["format"] == checkpoint.PRUNING_FORMAT
    assert card["pruning"]["widths"] == checkpoint.layer_widths(model) == art.metrics["widths"]


def test_replay_refuses_a_changed_architecture(tmp_path, data, src):
    art = P.prune(src, _cfg(steps=1, recovery_epochs=0), tmp_path / "out", prepared=data)
    card = checkpoint.read_card(art.path)
    card["pruning"]["widths"]["features.0.0"] = 12  # a record that no longer matches what the replay gives
    model = checkpoint.build_from_card(card)
    with pytest.raises(checkpoint.CheckpointError, match="features.0.0"):
        checkpoint.replay_pruning(model, card["pruning"], "test")
    with pytest.raises(checkpoint.CheckpointError, match="pruning record format"):
        checkpoint.replay_pruning(checkpoint.build_from_card(card), {**card["pruning"], "format": "x"}, "test")


def test_pruned_weights_that_do_not_fit_are_a_checkpoint_error(tmp_path, data, src):
    from safetensors.torch import save_file

    art = P.prune(src, _cfg(steps=1, recovery_epochs=0), tmp_path / "out", prepared=data)
    card = checkpoint.read_card(art.path)
    state = checkpoint.load_state(art.path)
    state["features.0.0.weight"] = torch.zeros(3, 1, 3, 3)  # not the replayed width
    bad = tmp_path / "bad.safetensors"
    save_file(state, str(bad), metadata={checkpoint.CARD_KEY: json.dumps(card)})
    with pytest.raises(checkpoint.CheckpointError, match="do not fit the replayed pruned fer_vgg"):
        checkpoint.load_model(bad)


def test_a_residual_net_prunes_with_its_adds_coupled_and_replays(tmp_path, data):
    """fer_resnet (the issue's other student family): a block's output conv and its shortcut feed one add, so
    DepGraph prunes them together; the pruned net reloads through the replay and computes what the pruned one did."""
    src = tiny_artifact(tmp_path, "r", arch="fer_resnet", widths=(16, 32), depth=1, steps=10)
    art = P.prune(src, _cfg(steps=1, recovery_epochs=0), tmp_path / "out", prepared=data)
    w = art.metrics["widths"]
    assert w["blocks.1.conv2"] == w["blocks.1.short.0"] < 32 and w["stem.0"] == w["blocks.0.conv2"] < 16
    assert w["head"] == 7 and art.metrics["macs"] < 0.5 * art.metrics["macs_parent"]
    assert art.metrics["reload_max_abs_diff"] < 1e-4
    pruned, _ = checkpoint.load_model(art.path)
    assert checkpoint.layer_widths(pruned) == w


def test_load_model_reads_unpruned_checkpoints(tmp_path):
    src = tiny_artifact(tmp_path, widths=(8, 16), depth=1, steps=1)
    model, card = checkpoint.load_model(src.path)
    assert "pruning" not in card and registry.count_params(model) == src.metrics["params"]
    assert np.isfinite(model(torch.zeros(1, 1, 48, 48)).detach().numpy()).all()


def test_recovery_cache_is_the_distill_stages_with_its_tta(tmp_path, data, src):
    """Pruning recovery opens the very cache a flip-TTA distill run built (same key), not a plain-logit one."""
    from optimize.kd import LogitCache, TeacherSignal

    cfg = _cfg(cache_dir=str(tmp_path / "logits"), teacher_tta="flip", cache_epochs=2)
    built = LogitCache.build(TeacherSignal.of([src], "flip"), data.train_x, cfg.aug, cfg.loop.seed, 2,
                             tmp_path / "logits")
    got = P._logit_cache(src, data, cfg)
    assert got.roots == built.roots and got.members[0].meta["tta"] == "flip"
    plain = P._logit_cache(src, data, _cfg(cache_dir=str(tmp_path / "logits"), cache_epochs=2))
    assert plain.roots != built.roots and plain.members[0].meta["tta"] == "none"
    with pytest.raises(ValueError, match="teacher_tta"):
        _cfg(teacher_tta="fivecrop")


def test_a_step_without_recovery_reports_validation_under_the_loops_tta(tmp_path, data, src, monkeypatch):
    """``loop.val_tta`` is the TTA of every validation figure of the stage: a step with recovery reports its
    recovery's (trainer.fit), a step without one the pruned net's under the same TTA."""
    from optimize import trainer

    real, asked = trainer.predict_logits, []

    def spy(model, images, *a, **k):
        asked.append((len(images), k.get("tta", "none")))
        return real(model, images, *a, **k)

    monkeypatch.setattr(trainer, "predict_logits", spy)
    cfg = _cfg(steps=1, recovery_epochs=0, loop=LoopConfig(epochs=1, batch_size=32, val_tta="flip"))
    art = P.prune(src, cfg, tmp_path / "out", prepared=data)
    model, _ = checkpoint.load_model(art.path)
    flip = float((trainer.predict_logits(model, data.val_x, PRE, tta="flip").argmax(1) == data.val_y).mean())
    assert art.metrics["steps"][0]["val_acc"] == pytest.approx(flip)
    assert (len(data.val_x), "flip") in asked and (len(data.val_x), "none") not in asked
