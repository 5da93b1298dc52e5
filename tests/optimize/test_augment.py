from __future__ import annotations

import numpy as np
import pytest
import torch

from ferry_robot.preprocess import ContractError, Preprocess
from optimize import augment, trainer


def _crop(seed: int = 0, shape=(61, 53)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def test_formula_and_layout() -> None:
    p = Preprocess(size=(48, 48), color="gray", mean=(0.5,), std=(0.25,))
    crop = _crop(shape=(48, 48))
    x = p([crop])
    assert x.shape == (1, 1, 48, 48) and x.dtype == np.float32
    np.testing.assert_allclose(x[0, 0], (crop / 255.0 - 0.5) / 0.25, rtol=1e-6, atol=1e-6)


def test_gray3_replicates_and_uses_per_channel_stats() -> None:
    p = Preprocess(size=(64, 64), color="gray3", mean=(0.1, 0.2, 0.3), std=(0.5, 0.5, 0.5),
                   interpolation="linear")
    x = p([_crop()])
    assert x.shape == (1, 3, 64, 64)
    np.testing.assert_allclose(x[0, 0] - x[0, 1], 0.2, atol=1e-5)  # (p-0.1)/0.5 - (p-0.2)/0.5


def test_same_crop_same_tensor_in_training_evaluation_and_runtime() -> None:
    """The trainer's torch path, the evaluation path and the robot's numpy path agree on the same crop."""
    p = Preprocess(size=(48, 48), color="gray", mean=(0.5,), std=(0.25,))
    crops = [_crop(s, (48, 48)) for s in range(4)]
    robot = p(crops)
    ident = augment.sample_params(4, augment.AugConfig(enabled=False), torch.Generator().manual_seed(0))
    train = trainer.to_input(augment.apply(torch.from_numpy(np.stack(crops)), ident), p).numpy()
    np.testing.assert_allclose(train, robot, rtol=0, atol=1e-6)
    from ferry.splits import resize_all

    big = [_crop(s, (120, 100)) for s in range(4)]
    np.testing.assert_array_equal(p.normalize(resize_all(np.stack(big), p)), p(big))


def test_color_frames_are_converted_to_gray() -> None:
    p = Preprocess()
    bgr = np.dstack([_crop(1, (48, 48))] * 3)
    np.testing.assert_array_equal(p([bgr]), p([bgr[:, :, 0]]))


def test_manifest_block_round_trips() -> None:
    p = Preprocess(size=(64, 64), color="gray3", mean=(0.5,), std=(0.25,), interpolation="linear")
    m = p.to_manifest("input")
    assert m["shape"] == [-1, 3, 64, 64] and m["layout"] == "NCHW" and m["mean"] == [0.5, 0.5, 0.5]
    assert Preprocess.from_dict(m) == Preprocess(size=(64, 64), color="gray3", mean=(0.5,) * 3, std=(0.25,) * 3,
                                                 interpolation="linear")


@pytest.mark.parametrize("kw,match", [({"color": "rgb"}, "color must be"), ({"interpolation": "lanczos9"},
                                      "interpolation"), ({"std": (0.0,)}, "std must be finite numbers"),
                                     ({"color": "gray3", "mean": (0.1, 0.2)}, "mean must have 1 or 3")])
def test_bad_contract(kw: dict, match: str) -> None:
    with pytest.raises(ContractError, match=match):
        Preprocess(**kw)


def test_unknown_key_refused() -> None:
    d = Preprocess().to_dict()
    d["gamma"] = 2.2
    with pytest.raises(ContractError, match="gamma"):
        Preprocess.from_dict(d)
