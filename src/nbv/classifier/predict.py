"""The one batched prediction API that the environment and the evaluation share.

Why a dedicated class: the released implementation ran a 224 px float32 CNN at batch 1 (~75 ms of
a ~160 ms step), and the CNN still dominates an environment step at 64-128 px.
:class:`Predictor` always runs in eval mode under ``torch.inference_mode`` and, unless asked for the
plain reference, folds every BatchNorm into the preceding convolution, uses ``channels_last`` and,
where the hardware has fast bf16 (CUDA, or a CPU with AMX / AVX512-BF16), bf16 autocast
(indicative measurements on a 2-vCPU AMX Xeon: 10 ms -> 8 ms -> 3 ms per 64 px image). A fast path
must be checked against float32 with :func:`agreement` before its numbers are trusted.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from nbv.classifier.basicnet import Unit, preprocess
from nbv.classifier.checkpoint import load_checkpoint, model_from_checkpoint

FastMode = Literal["auto", "reference", "fp32", "bf16"]
#: the values of ``classifier.inference`` and of ``Predictor(inference=...)``
INFERENCE_PATHS: tuple[str, ...] = ("auto", "reference", "fp32", "bf16")

# ----------------------------------------------------------------------------- devices


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``"auto"`` -> the first CUDA device when there is one, else the CPU."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def cpu_has_fast_bf16() -> bool:
    """True when this CPU executes bf16 matrix maths natively (AMX tiles or AVX512-BF16)."""
    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        fn = getattr(torch.cpu, probe, None)
        if fn is not None:
            with contextlib.suppress(Exception):
                if fn():
                    return True
    with contextlib.suppress(Exception):  # older torch: the capability dictionary
        caps = torch._C._cpu._get_cpu_capability()  # type: ignore[attr-defined]
        if isinstance(caps, dict):
            return bool(caps.get("amx_bf16") or caps.get("avx512_bf16"))
    return False


def bf16_is_fast(device: torch.device) -> bool:
    """Whether bf16 autocast is expected to speed things up (not merely to run) on ``device``."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type == "cpu":
        return cpu_has_fast_bf16()
    return False


def autocast_context(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager[Any]:
    """bf16 autocast on ``device`` when ``enabled``; otherwise a no-op."""
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


# ----------------------------------------------------------------------------- BN folding


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """A copy of an eval-mode ``model`` with each Unit's BatchNorm folded into its convolution.

    In eval mode BN is the affine map ``y = gamma * (x - mean) / sqrt(var + eps) + beta``, so it can
    be absorbed into the conv weights (``w * s``) and a conv bias (``beta - mean * s``): one pass
    over memory instead of two, same outputs up to float rounding.
    """
    folded = copy.deepcopy(model).eval()
    for module in folded.modules():
        if isinstance(module, Unit) and isinstance(module.bn, nn.BatchNorm2d):
            module.conv = _fold_conv_bn(module.conv, module.bn)
            module.bn = nn.Identity()
    return folded


def _fold_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    assert bn.running_mean is not None and bn.running_var is not None
    with torch.no_grad():
        gamma = bn.weight if bn.weight is not None else torch.ones_like(bn.running_mean)
        beta = bn.bias if bn.bias is not None else torch.zeros_like(bn.running_mean)
        scale = gamma / torch.sqrt(bn.running_var + bn.eps)
        fused = nn.Conv2d(
            conv.in_channels,
            conv.out_channels,
            conv.kernel_size,  # type: ignore[arg-type]
            stride=conv.stride,  # type: ignore[arg-type]
            padding=conv.padding,  # type: ignore[arg-type]
            dilation=conv.dilation,  # type: ignore[arg-type]
            groups=conv.groups,
            bias=True,
        ).to(device=conv.weight.device, dtype=conv.weight.dtype)
        fused.weight.copy_(conv.weight * scale.view(-1, 1, 1, 1))
        old_bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
        assert fused.bias is not None
        fused.bias.copy_(beta + (old_bias - bn.running_mean) * scale)
    return fused


# ----------------------------------------------------------------------------- predictor


class Predictor:
    """Batched class probabilities for uint8 views.

    Args:
        model: a BasicNet (or any module mapping normalised NCHW floats to logits). It is copied,
            never modified.
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``, ``"cuda:N"``.
        inference: the inference path (config key ``classifier.inference``): ``"reference"`` = the plain float32 model (eval mode, inference mode only);
            ``"fp32"`` = BN folded + channels_last, run as a frozen TorchScript graph
            (``torch.jit.optimize_for_inference``: conv+ReLU fused, no Python per layer; ~15 %
            faster at batch 1 here; the eager module is used if tracing fails); ``"bf16"`` = BN
            folded + channels_last + bf16 autocast, even where
            bf16 is slow; ``"auto"`` = ``"bf16"`` where the device has fast bf16, else ``"fp32"``.
        threads: torch CPU threads to use (0 = leave as is). This is process-wide: in a worker or a
            vectorised env set 1, since two busy OpenMP threads on a shared core slow a step ~10x.
        batch_size: the largest batch run at once (bounds memory for big inputs).
        class_names: names of the output classes (for reports).
    """

    def __init__(
        self,
        model: nn.Module,
        device: str | torch.device = "auto",
        inference: str = "auto",
        threads: int = 0,
        batch_size: int = 256,
        class_names: Sequence[str] | None = None,
    ) -> None:
        if inference not in INFERENCE_PATHS:
            raise ValueError(
                f"inference must be one of {', '.join(INFERENCE_PATHS)} (got {inference!r})"
            )
        if threads < 0:
            raise ValueError(f"threads must be >= 0 (got {threads})")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 (got {batch_size})")
        if threads > 0:
            torch.set_num_threads(threads)
        self.device = resolve_device(device)
        if inference == "auto":
            inference = "bf16" if bf16_is_fast(self.device) else "fp32"
        #: the inference path in use ("auto" resolved)
        self.inference: str = inference
        self.batch_size = batch_size
        net = copy.deepcopy(model).eval()
        if inference != "reference":
            net = fold_batchnorm(net)
        net = net.to(self.device)
        if inference != "reference":
            net = net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        for p in net.parameters():
            p.requires_grad_(False)
        self.model = net
        self.use_bf16 = inference == "bf16"
        # fp32 only: frozen graphs per input shape (C, H, W), made on first use
        self._graphs: dict[tuple[int, ...], Any] = {}
        self.n_classes = int(getattr(model, "n_classes", 0)) or None
        #: the image size the model was trained at (None: not known)
        self.image_size_px = int(getattr(model, "image_size_px", 0)) or None
        self.class_names: list[str] | None = list(class_names) if class_names is not None else None

    @classmethod
    def from_checkpoint(
        cls,
        path: Path | str,
        device: str | torch.device = "auto",
        inference: str = "auto",
        threads: int = 0,
        batch_size: int = 256,
    ) -> Predictor:
        """A predictor for a ``best.pt``/``last.pt`` written by :func:`nbv.classifier.train_classifier`."""
        data = load_checkpoint(path)
        model = model_from_checkpoint(data, path)
        names = data.get("class_names")
        return cls(model, device, inference, threads, batch_size, class_names=names)

    def predict_proba(self, images_uint8_nhwc: np.ndarray) -> np.ndarray:
        """Softmax probabilities (N, C) float32 for uint8 images (N, H, W, 3) or one (H, W, 3)."""
        images = np.asarray(images_uint8_nhwc)
        if images.ndim == 3:
            images = images[None]
        if len(images) == 0:
            return np.zeros((0, self.n_classes or 0), dtype=np.float32)
        out = []
        with torch.inference_mode():
            for start in range(0, len(images), self.batch_size):
                chunk = images[start : start + self.batch_size]
                x = preprocess(chunk, self.device)
                with autocast_context(self.device, self.use_bf16):
                    logits = self._forward(x)
                out.append(torch.softmax(logits.float(), dim=1).cpu().numpy())
        return np.concatenate(out, axis=0).astype(np.float32, copy=False)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.inference != "fp32":
            return self.model(x)
        key = tuple(x.shape[1:])
        graph = self._graphs.get(key)
        if graph is None:
            graph = self._graphs[key] = self._frozen_graph(x)
        return graph(x)

    def _frozen_graph(self, x: torch.Tensor) -> Any:
        """The model traced on ``x`` and frozen for inference; the eager model if that fails."""
        import warnings

        try:
            with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                example = x.clone()  # a normal tensor: tracing refuses inference-mode tensors
                traced = torch.jit.trace(self.model, example, check_trace=False)
                graph = torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval()))
                graph(example)  # run once: the first call of a frozen graph is slow
            return graph
        except Exception:  # a model TorchScript cannot trace: stay eager
            return self.model

    def predict_labels(self, images_uint8_nhwc: np.ndarray) -> np.ndarray:
        """Arg-max class (N,) int64."""
        return self.predict_proba(images_uint8_nhwc).argmax(axis=1)

    def __repr__(self) -> str:
        return f"Predictor(device={self.device}, inference={self.inference}, batch_size={self.batch_size})"


def agreement(
    predictor_a: Predictor, predictor_b: Predictor, images: np.ndarray, batch_size: int = 256
) -> float:
    """Fraction of images on which two predictors pick the same class (1.0 = all agree).

    Use it to accept a fast path: e.g. require ``agreement(bf16, reference, test_set) >= 0.999``.
    Images are read ``batch_size`` at a time, so a memmapped test set is never loaded whole.
    """
    n = len(images)
    if n == 0:
        raise ValueError("agreement needs at least one image")
    same = 0
    for start in range(0, n, batch_size):
        chunk = np.asarray(images[start : start + batch_size])
        same += int(np.sum(predictor_a.predict_labels(chunk) == predictor_b.predict_labels(chunk)))
    return same / n
