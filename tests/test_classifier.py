"""Tests of nbv.classifier: architecture, metrics, the shared predictor and the training loop.

Everything runs on tiny inputs (32 px, width 0.25, 3 classes) so the file stays fast on 2 cores.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from nbv.classifier import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    BasicNet,
    Predictor,
    accuracy,
    agreement,
    augment_batch,
    confidence_difference,
    confusion_matrix,
    count_layers,
    fold_batchnorm,
    fuse_probabilities,
    per_class_accuracy,
    preprocess,
    train_classifier,
)
from nbv.classifier.checkpoint import load_checkpoint
from nbv.config import ClassifierConfig
from nbv.errors import DataError

torch.set_num_threads(1)  # the thread trap: never compete with other work for both cores

# ----------------------------------------------------------------------------- fixtures


def coloured_squares(n: int, seed: int, px: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """A separable toy set: a red, green or blue square of random size/place on white."""
    rng = np.random.default_rng(seed)
    images = np.full((n, px, px, 3), 255, np.uint8)
    labels = rng.integers(0, 3, n)
    colours = np.array([[220, 30, 30], [30, 200, 30], [30, 30, 220]], np.uint8)
    for i in range(n):
        side = int(rng.integers(px // 4, px // 2))
        r, c = rng.integers(0, px - side, 2)
        images[i, r : r + side, c : c + side] = colours[labels[i]]
    return images, labels


@pytest.fixture(scope="module")
def squares() -> dict[str, np.ndarray]:
    xtr, ytr = coloured_squares(96, 0)
    xva, yva = coloured_squares(48, 1)
    return {"xtr": xtr, "ytr": ytr, "xva": xva, "yva": yva}


TINY = ClassifierConfig(width=0.25, epochs=2, batch_size=8, lr=3e-3, bf16=False)


def random_bn_model(seed: int = 0, head: str = "paper") -> BasicNet:
    """A small BasicNet whose BatchNorms have non-trivial statistics and affine parameters."""
    torch.manual_seed(seed)
    model = BasicNet(3, head=head, width=0.25, image_size_px=32)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            with torch.no_grad():
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    return model.eval()


# ----------------------------------------------------------------------------- architecture


def test_layer_count_is_the_papers_62() -> None:
    assert count_layers(BasicNet(18)) == 62
    assert count_layers(BasicNet(18, head="code")) == 62
    convs = [m for m in BasicNet(18).modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [32] * 3 + [64] * 4 + [128] * 7
    assert all(c.kernel_size == (3, 3) and c.padding == (1, 1) and c.bias is None for c in convs)
    assert BasicNet(18).classifier.in_features == 128


def test_width_rounds_and_keeps_at_least_4_channels() -> None:
    convs = [m for m in BasicNet(3, width=0.05).modules() if isinstance(m, torch.nn.Conv2d)]
    assert min(c.out_channels for c in convs) == 4
    assert BasicNet(3, width=0.25).classifier.in_features == 32


@pytest.mark.parametrize("size_px", [8, 17, 32, 48])
def test_paper_head_output_shape(size_px: int) -> None:
    model = BasicNet(5, width=0.25).eval()
    with torch.inference_mode():
        assert model(torch.zeros(2, 3, size_px, size_px)).shape == (2, 5)


@pytest.mark.parametrize("size_px", [32, 64])
def test_code_head_output_shape(size_px: int) -> None:
    model = BasicNet(5, head="code", width=0.25, image_size_px=size_px).eval()
    with torch.inference_mode():
        assert model(torch.zeros(2, 3, size_px, size_px)).shape == (2, 5)


def test_code_head_at_224_has_6272_features() -> None:
    # Shape inference on the meta device: no 224 px convolution is computed.
    model = BasicNet(18, head="code", width=1.0, image_size_px=224).to("meta")
    assert model.classifier.in_features == 7 * 7 * 128 == 6272
    assert model(torch.empty(1, 3, 224, 224, device="meta")).shape == (1, 18)


def test_code_head_rejects_too_small_inputs() -> None:
    with pytest.raises(ValueError, match="32 px"):
        BasicNet(3, head="code", image_size_px=16)


def test_preprocess_normalises_and_is_channels_last() -> None:
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (2, 5, 6, 3), dtype=np.uint8)
    x = preprocess(images, "cpu")
    assert x.shape == (2, 3, 5, 6) and x.dtype == torch.float32
    assert x.is_contiguous(memory_format=torch.channels_last)
    mean, std = np.array(IMAGENET_MEAN), np.array(IMAGENET_STD)
    expected = ((images / 255.0 - mean) / std).transpose(0, 3, 1, 2)
    np.testing.assert_allclose(x.numpy(), expected, atol=1e-5)
    # one (H, W, C) image, a read-only array and a tensor give the same numbers
    ro = images.copy()
    ro.flags.writeable = False
    np.testing.assert_allclose(preprocess(ro)[1].numpy(), x[1].numpy())
    np.testing.assert_allclose(preprocess(images[0])[0].numpy(), x[0].numpy())
    np.testing.assert_allclose(preprocess(torch.from_numpy(images)).numpy(), x.numpy())
    with pytest.raises(ValueError, match="uint8"):
        preprocess(images.astype(np.float32))


def test_package_does_not_import_the_simulator() -> None:
    code = (
        "import sys, nbv.classifier; "
        "bad = [m for m in ('gymnasium', 'pybullet') if m in sys.modules]; "
        "sys.exit(1 if bad else 0)"
    )
    src = Path(__file__).resolve().parents[1] / "src"
    env = {"PYTHONPATH": str(src), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    assert subprocess.run([sys.executable, "-c", code], env=env, check=False).returncode == 0


# ----------------------------------------------------------------------------- metrics


@pytest.mark.parametrize(
    ("probs", "target", "expected"),
    [
        ([0.7, 0.2, 0.1], 0, 0.5),
        ([0.7, 0.2, 0.1], 1, -0.5),  # target not the arg-max -> negative
        ([0.7, 0.2, 0.1], 2, -0.6),
        ([0.4, 0.4, 0.2], 0, 0.0),  # tie for first place -> 0
        ([0.4, 0.4, 0.2], 2, -0.2),
        ([0.9, 0.1], 0, 0.8),  # n = 2: 2p - 1
        ([0.9, 0.1], 1, -0.8),
        ([1.0, 0.0, 0.0], 0, 1.0),
        ([0.0, 1.0, 0.0], 0, -1.0),
        ([0.25, 0.25, 0.25, 0.25], 3, 0.0),
    ],
)
def test_confidence_difference_table(probs: list[float], target: int, expected: float) -> None:
    got = confidence_difference(np.array(probs), target)
    assert isinstance(got, float)
    assert got == pytest.approx(expected, abs=1e-12)


def test_confidence_difference_batch() -> None:
    probs = np.array([[0.7, 0.2, 0.1], [0.4, 0.4, 0.2], [0.1, 0.3, 0.6]])
    np.testing.assert_allclose(confidence_difference(probs, np.array([0, 1, 1])), [0.5, 0.0, -0.3])
    np.testing.assert_allclose(confidence_difference(probs, 0), [0.5, 0.0, -0.5])
    with pytest.raises(ValueError):
        confidence_difference(probs, 3)
    with pytest.raises(ValueError):
        confidence_difference(np.array([1.0]), 0)


def _simplex(n: int) -> st.SearchStrategy[np.ndarray]:
    weights = hnp.arrays(np.float64, n, elements=st.floats(0.0, 1.0))
    return weights.filter(lambda w: w.sum() > 1e-6).map(lambda w: w / w.sum())


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 8).flatmap(lambda n: st.tuples(_simplex(n), st.integers(0, n - 1))))
def test_confidence_difference_properties(case: tuple[np.ndarray, int]) -> None:
    probs, target = case
    d = confidence_difference(probs, target)
    assert -1.0 - 1e-12 <= d <= 1.0 + 1e-12
    assert (d > 0) == (probs[target] > np.delete(probs, target).max())


@settings(max_examples=40, deadline=None)
@given(st.floats(0.0, 1.0), st.integers(0, 1))
def test_confidence_difference_two_classes_is_2p_minus_1(p: float, target: int) -> None:
    probs = np.array([p, 1.0 - p])
    assert confidence_difference(probs, target) == pytest.approx(2 * probs[target] - 1, abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 6).flatmap(lambda n: st.lists(_simplex(n), min_size=1, max_size=6)))
def test_fuse_probabilities_properties(views: list[np.ndarray]) -> None:
    fused = fuse_probabilities(views)
    assert np.all(np.isfinite(fused)) and np.all(fused >= 0)
    assert fused.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(fuse_probabilities(views[::-1]), fused, atol=1e-9)  # order-free
    uniform = np.full_like(views[0], 1.0 / len(views[0]))
    np.testing.assert_allclose(fuse_probabilities([*views, uniform]), fused, atol=1e-9)


def test_fuse_probabilities_values() -> None:
    p = np.array([0.6, 0.3, 0.1])
    np.testing.assert_allclose(fuse_probabilities([p]), p)
    np.testing.assert_allclose(fuse_probabilities([p, p]), p**2 / np.sum(p**2))
    # 50 confident views would underflow a plain product; log space keeps the answer
    many = fuse_probabilities([np.array([1e-30, 1.0 - 1e-30])] * 50)
    np.testing.assert_allclose(many, [0.0, 1.0])
    # batched views (V, N, C)
    batch = fuse_probabilities(np.stack([np.tile(p, (4, 1))] * 2))
    assert batch.shape == (4, 3)
    np.testing.assert_allclose(batch.sum(axis=1), 1.0)


def test_accuracy_and_confusion_matrix_match_sklearn() -> None:
    from sklearn.metrics import confusion_matrix as sk_confusion

    rng = np.random.default_rng(0)
    y_true, y_pred = rng.integers(0, 4, 50), rng.integers(0, 4, 50)
    assert accuracy(y_true, y_pred) == pytest.approx(np.mean(y_true == y_pred))
    np.testing.assert_allclose(
        confusion_matrix(y_true, y_pred, 4, normalise=None),
        sk_confusion(y_true, y_pred, labels=range(4)),
    )
    np.testing.assert_allclose(
        confusion_matrix(y_true, y_pred, 4),
        sk_confusion(y_true, y_pred, labels=range(4), normalize="true"),
    )
    pca = per_class_accuracy(np.array([0, 0, 1, 1]), np.array([0, 1, 1, 1]), 3)
    np.testing.assert_allclose(pca, [0.5, 1.0, np.nan])


# ----------------------------------------------------------------------------- predictor


def test_folded_predictor_equals_the_plain_model() -> None:
    model = random_bn_model()
    images = np.random.default_rng(0).integers(0, 256, (6, 32, 32, 3), dtype=np.uint8)
    with torch.inference_mode():
        expected = torch.softmax(model(preprocess(images)), 1).numpy()
        folded = fold_batchnorm(model)
        np.testing.assert_allclose(
            folded(preprocess(images)).numpy(), model(preprocess(images)).numpy(), atol=1e-4
        )
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    fast = Predictor(model, device="cpu", inference="fp32", batch_size=4)  # two chunks
    ref = Predictor(model, device="cpu", inference="reference")
    got = fast.predict_proba(images)
    assert got.dtype == np.float32 and got.shape == (6, 3)
    np.testing.assert_allclose(got, expected, atol=1e-5)
    np.testing.assert_allclose(ref.predict_proba(images), expected, atol=1e-6)
    np.testing.assert_allclose(fast.predict_proba(images[0]), expected[:1], atol=1e-5)
    # fp32 really runs the frozen TorchScript graph (a silent fallback to eager would not fail above)
    assert [type(g).__name__ for g in fast._graphs.values()] == ["RecursiveScriptModule"]
    assert agreement(fast, ref, images) == 1.0
    # the caller's model is untouched
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())


def test_bf16_path_runs_and_agreement_is_a_fraction() -> None:
    model = random_bn_model(1)
    images = np.random.default_rng(1).integers(0, 256, (8, 32, 32, 3), dtype=np.uint8)
    bf16 = Predictor(model, device="cpu", inference="bf16")
    ref = Predictor(model, device="cpu", inference="reference")
    probs = bf16.predict_proba(images)
    assert probs.shape == (8, 3) and probs.dtype == np.float32
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-5)
    # agreement is the fraction of images with the same arg-max, read 3 images at a time
    same = np.mean(bf16.predict_labels(images) == ref.predict_labels(images))
    assert agreement(bf16, ref, images, batch_size=3) == pytest.approx(same)
    assert agreement(ref, ref, images, batch_size=3) == 1.0

    class Shifted:  # predicts the next class: agrees nowhere
        def predict_labels(self, x: np.ndarray) -> np.ndarray:
            return (ref.predict_labels(x) + 1) % 3

    assert agreement(Shifted(), ref, images, batch_size=5) == 0.0  # type: ignore[arg-type]
    assert Predictor(model, device="cpu", inference="auto").inference in ("fp32", "bf16")
    with pytest.raises(ValueError, match="inference"):
        Predictor(model, inference="int8")


# ----------------------------------------------------------------------------- training


def test_training_learns_separable_squares(squares: dict[str, np.ndarray], tmp_path: Path) -> None:
    cfg = dataclasses.replace(TINY, epochs=4)
    lines: list[str] = []
    result = train_classifier(
        squares["xtr"], squares["ytr"], squares["xva"], squares["yva"], 3, cfg, tmp_path, seed=0,
        log=lines.append, class_names=["red", "green", "blue"],
    )  # fmt: skip
    assert result.best_val_accuracy > 0.6  # chance is 1/3
    assert result.epochs_run == 4 and 1 <= result.best_epoch <= 4
    assert result.checkpoint == tmp_path / "best.pt" and result.checkpoint.exists()
    history = (tmp_path / "history.csv").read_text().splitlines()
    assert history[0].startswith("epoch,lr,train_loss") and len(history) == 5
    assert any((tmp_path / "tensorboard").iterdir())
    predictor = Predictor.from_checkpoint(result.checkpoint, device="cpu", inference="fp32")
    assert predictor.class_names == ["red", "green", "blue"]
    acc = accuracy(squares["yva"], predictor.predict_labels(squares["xva"]))
    assert acc == pytest.approx(result.best_val_accuracy)
    # running again finds the finished last.pt and does no more work
    again = train_classifier(
        squares["xtr"], squares["ytr"], squares["xva"], squares["yva"], 3, cfg, tmp_path, seed=0,
        log=lines.append,
    )  # fmt: skip
    assert again.best_val_accuracy == result.best_val_accuracy and again.epochs_run == 4


def test_resume_equals_an_uninterrupted_run(squares: dict[str, np.ndarray], tmp_path: Path) -> None:
    small = {k: v[:40] for k, v in squares.items()}
    cfg2 = dataclasses.replace(TINY, epochs=2, rotation_deg=30.0, hflip=True, lr_step_epochs=1)

    def run(cfg: ClassifierConfig, out: Path) -> None:
        train_classifier(
            small["xtr"], small["ytr"], small["xva"], small["yva"], 3, cfg, out, seed=3,
            log=lambda _: None,
        )  # fmt: skip

    run(cfg2, tmp_path / "straight")
    run(dataclasses.replace(cfg2, epochs=1), tmp_path / "resumed")  # "interrupted" after epoch 1
    assert load_checkpoint(tmp_path / "resumed" / "last.pt")["epoch"] == 1
    run(cfg2, tmp_path / "resumed")
    a = load_checkpoint(tmp_path / "straight" / "last.pt")
    b = load_checkpoint(tmp_path / "resumed" / "last.pt")
    assert a["epoch"] == b["epoch"] == 2
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key
    assert a["optimiser"]["param_groups"][0]["lr"] == b["optimiser"]["param_groups"][0]["lr"]
    drop = {"seconds"}
    assert [{k: v for k, v in r.items() if k not in drop} for r in a["history"]] == [
        {k: v for k, v in r.items() if k not in drop} for r in b["history"]
    ]
    # a changed recipe is refused rather than silently mixed
    with pytest.raises(DataError, match="batch_size"):
        run(dataclasses.replace(cfg2, epochs=3, batch_size=4), tmp_path / "resumed")


def test_finetune_and_bf16_paths(squares: dict[str, np.ndarray], tmp_path: Path) -> None:
    small = {k: v[:24] for k, v in squares.items()}
    args = (small["xtr"], small["ytr"], small["xva"], small["yva"], 3)
    base = train_classifier(
        *args, dataclasses.replace(TINY, epochs=1), tmp_path / "m", seed=0, log=lambda _: None
    )
    cfg = dataclasses.replace(
        TINY,
        epochs=5,
        lr_step_epochs=1,
        finetune_epochs=3,
        finetune_lr=1e-4,
        finetune_lr_step_epochs=2,
        bf16=True,
    )
    lines: list[str] = []
    tuned = train_classifier(
        *args, cfg, tmp_path / "m_pre", seed=0, init_checkpoint=base.checkpoint, log=lines.append
    )
    assert tuned.epochs_run == 3  # finetune_epochs replaces epochs
    assert any("fine-tuning" in line for line in lines)
    # finetune_lr replaces lr, and finetune_lr_step_epochs the step (lr_step_epochs=1 would
    # divide it after the first epoch)
    lrs = [line.split(", lr ")[1].split(",")[0] for line in lines if ", lr " in line]
    assert TINY.lr != 1e-4 and lrs == ["1.00e-04", "1.00e-04", "1.00e-05"], lines
    with pytest.raises(DataError, match="n_classes"):
        train_classifier(
            small["xtr"], small["ytr"], small["xva"], small["yva"], 4, TINY, tmp_path / "bad",
            seed=0, init_checkpoint=base.checkpoint, log=lambda _: None,
        )  # fmt: skip


def test_augmentation_fills_white_and_is_seeded() -> None:
    white = preprocess(np.full((2, 16, 16, 3), 255, np.uint8))
    rotated = augment_batch(white, torch.Generator().manual_seed(0), 45.0, hflip=True)
    np.testing.assert_allclose(rotated.numpy(), white.numpy(), atol=1e-5)
    images = preprocess(np.random.default_rng(0).integers(0, 256, (3, 16, 16, 3), dtype=np.uint8))
    same = augment_batch(images, torch.Generator().manual_seed(0), 0.0, hflip=False)
    assert torch.equal(same, images)
    a = augment_batch(images, torch.Generator().manual_seed(5), 30.0, hflip=True)
    b = augment_batch(images, torch.Generator().manual_seed(5), 30.0, hflip=True)
    assert torch.equal(a, b) and not torch.equal(a, images)


def test_corrupt_checkpoint_is_a_data_error(squares: dict[str, np.ndarray], tmp_path: Path) -> None:
    small = {k: v[:16] for k, v in squares.items()}
    out = tmp_path / "run"
    args = (small["xtr"], small["ytr"], small["xva"], small["yva"], 3)
    train_classifier(*args, dataclasses.replace(TINY, epochs=1), out, seed=0, log=lambda _: None)
    last = out / "last.pt"
    last.write_bytes(last.read_bytes()[:100])  # truncated mid-write by something other than us
    with pytest.raises(DataError, match=r"last\.pt.*does not match the SHA-256.*delete it"):
        Predictor.from_checkpoint(last)
    (out / "last.pt.sha256").unlink()  # a checkpoint of an nbv before the records: still refused
    with pytest.raises(DataError, match=r"last\.pt.*truncated or corrupted.*delete it and rerun"):
        Predictor.from_checkpoint(last)
    with pytest.raises(DataError, match=r"last\.pt.*delete it and rerun"):
        train_classifier(
            *args, dataclasses.replace(TINY, epochs=2), out, seed=0, log=lambda _: None
        )
    junk = tmp_path / "junk.pt"
    torch.save({"something": 1}, junk)
    with pytest.raises(DataError, match="not an nbv classifier checkpoint"):
        Predictor.from_checkpoint(junk)
    with pytest.raises(DataError, match="does not exist"):
        Predictor.from_checkpoint(tmp_path / "missing.pt")


def test_equal_checkpoints_are_equal_files(tmp_path: Path):
    from nbv.classifier.checkpoint import save

    payload = {"format": "x", "model": {"w": torch.arange(4.0)}}
    save(tmp_path / "a" / "best.pt", payload)
    save(tmp_path / "b" / "best.pt", payload)  # another folder, another temporary name
    assert (tmp_path / "a" / "best.pt").read_bytes() == (tmp_path / "b" / "best.pt").read_bytes()
