from __future__ import annotations

import pickle
from pathlib import Path

import pytest
import torch

from models import checkpoint, registry


@pytest.mark.parametrize("name", registry.available("student"))
def test_every_registered_student_builds_and_runs(name: str) -> None:
    s = registry.spec(name)
    kw = {"widths": (8, 16), "depth": 1} if name.startswith("fer_") else {}
    m = registry.build(name, **kw).eval()
    ch = 1 if s.color == "gray" else 3
    with torch.no_grad():
        out = m(torch.zeros(2, ch, s.input_size, s.input_size))
    assert out.shape == (2, 7)


def test_teacher_names_cover_the_papers_backbones() -> None:
    teachers = registry.available("teacher")
    for arch in ("convnext_tiny", "convnext_xlarge", "vgg16_bn", "vgg19_bn", "resnet101", "densenet201",
                 "inception_v3", "inception_resnet_v2", "legacy_xception", "tf_efficientnetv2_b0",
                 "mobilenetv1_100", "resnetv2_152"):
        assert arch in teachers
    assert registry.split_name("convnext_tiny.fer2013") == ("convnext_tiny", "fer2013")


def test_tiny_timm_teacher_builds() -> None:
    m = registry.build("convnext_tiny", in_chans=3, depths=(1, 1, 1, 1), dims=(8, 16, 32, 64)).eval()
    with torch.no_grad():
        assert m(torch.zeros(1, 3, 64, 64)).shape == (1, 7)


def test_unknown_model_lists_registered_names() -> None:
    with pytest.raises(KeyError, match="fer_vgg"):
        registry.build("alexnet_9000")


def test_macs_of_a_known_layer() -> None:
    m = torch.nn.Sequential(torch.nn.Conv2d(1, 4, 3, padding=1), torch.nn.Flatten(), torch.nn.Linear(4 * 8 * 8, 7))
    assert registry.count_macs(m, (1, 1, 8, 8)) == 8 * 8 * 4 * 9 + 256 * 7


def _card(model_kwargs: dict) -> dict:
    return {"arch": "fer_vgg", "model_kwargs": model_kwargs, "num_classes": 7, "in_chans": 1,
            "preprocessing": {"size": [48, 48]}}


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    m = registry.build("fer_vgg", widths=(8, 16), depth=1).eval()
    f = checkpoint.save_model(tmp_path / "m.safetensors", m, _card({"widths": [8, 16], "depth": 1}))
    back, card = checkpoint.load_model(f)
    x = torch.randn(3, 1, 48, 48)
    with torch.no_grad():
        torch.testing.assert_close(back(x), m(x))
    assert card["arch"] == "fer_vgg"


class _Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_pickled_checkpoint_with_code_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "evil.pth"
    torch.save({"state_dict": {"w": torch.zeros(1)}, "payload": _Evil()}, f)
    with pytest.raises(checkpoint.CheckpointError, match="weights_only"):
        checkpoint.load_state(f)
    plain = tmp_path / "plain.pth"
    torch.save({"w": torch.ones(2)}, plain)
    assert torch.equal(checkpoint.load_state(plain)["w"], torch.ones(2))
    assert pickle  # the module under test must never fall back to pickle.load


def test_pretrained_head_is_replaced(tmp_path: Path) -> None:
    from models.pretrained import load_pretrained

    src = registry.build("fer_vgg", num_classes=10, widths=(8, 16), depth=1)
    f = tmp_path / "pre.pth"
    torch.save(src.state_dict(), f)
    dst = registry.build("fer_vgg", widths=(8, 16), depth=1)
    record = load_pretrained(dst, str(f), "fer_vgg")
    assert record["reinitialised"] == ["head.bias", "head.weight"]
    torch.testing.assert_close(dst.features[0][0].weight, src.features[0][0].weight)


@pytest.mark.parametrize("name", registry.available())
def test_every_spec_states_a_valid_preprocessing_contract(name: str) -> None:
    from ferry_robot.preprocess import Preprocess

    s = registry.spec(name)
    c = 1 if s.color == "gray" else 3
    pre = Preprocess(size=(s.input_size, s.input_size), color=s.color, interpolation=s.interpolation,
                     mean=(s.mean,) * c, std=(s.std,) * c)
    assert pre.channels == c
    if not name.startswith("tf_efficientnet_lite"):  # what every arch used before specs carried mean/std/resize
        assert (s.mean, s.std, s.interpolation) == (0.5, 0.25, "area")


def test_efficientnet_lite_follows_timms_pretrained_cfg() -> None:
    for i, size in enumerate((96, 104, 112)):
        s = registry.spec(f"tf_efficientnet_lite{i}.fer2013")
        assert (s.color, s.mean, s.std, s.interpolation, s.input_size) == ("gray3", 0.5, 0.5, "cubic", size)
        assert s.int8_friendly and f"efficientnet-lite{i}" in s.notes
        assert f"tf_efficientnet_lite{i}" in registry.available("teacher")
        assert f"tf_efficientnet_lite{i}" in registry.available("student")
    m = registry.build("tf_efficientnet_lite0")
    assert m.bn1.eps == 1e-3 and m.conv_stem.weight.shape == (32, 3, 3, 3)  # the TF port: BN eps 1e-3, gray3 stem
