"""CNN bone-surface detector: a small U-Net, its shipped weights and the surface curve.

The network segments the annotated bone area (the simulator's ``bone_mask``: a band of
1.5 mm centred on the visible bone surface) in a 256 x 256 B-mode frame; the surface is
then read off the probability map, one row per column (:func:`surface_from_probability`)::

    from bone_eval.cnn import CNNDetector

    det = CNNDetector()                      # shipped weights, "cuda" when available
    rows = det.detect(image, spacing)        # (H, W) uint8 -> (W,) float, nan = no bone
    rows = det.detect_batch(images)          # (N, H, W) uint8 -> (N, W), batched

Model (:class:`UNet`, :class:`UNetConfig`): a stride-2 stem convolution takes the frame
to half resolution, four encoder levels of two 3 x 3 convolutions (batch norm, ReLU) with
8, 16, 32, 64 channels and 2 x 2 max pooling, a 128-channel bottleneck, a decoder of
transposed convolutions with skip connections, and a 1 x 1 head whose logits are
upsampled (bilinear) back to the input size. About 0.5 M parameters; the half-resolution
trunk is what keeps it above 50 frames/s on two CPU cores (the bone band is 4 to 10 rows
thick at 256 rows, so half resolution loses nothing the curve needs).
Input on a physical grid: every frame is resampled by its pixel spacing to the grid the
network was trained on (:data:`GRID_SPACING`, 0.15 x 0.156 mm, stored with the weights),
never squeezed to a fixed size: a field of view of another width or depth stays that
width or depth in mm, padded (zeros: no echo) to a multiple of the network's stride and
cut into overlapping tiles when larger than :data:`MAX_TILE`; the rows are mapped back
onto the frame's pixels. Input normalisation: stored with the weights (``grey / 127.5 -
1``, or ``"percentile"``: the frame's 1st and 99.5th grey-level percentiles to -1 and 1).
Input channels, stored with the weights too (:data:`INPUTS`, :func:`network_input`): the
normalised frame, and optionally the classical detector's filter maps of it (phase
symmetry, shadow) for a filter-layer-guided network; the shipped weights take the frame
only (``docs/bone_eval.md``).

Weights ship in the package (``bone_eval/weights/unet_bone.pt``, a ``torch.save``
dictionary loaded with ``weights_only=True``: the model configuration, the state dict
and the training summary); ``python -m usacq.train_cnn`` rebuilds them
reproducibly. A missing file raises :class:`WeightsNotFoundError` naming the path and
the command. At load, batch norm is folded into the convolutions.

Threads: :class:`CNNDetector` sets ``torch.set_num_threads(2)`` on the CPU by default
(``num_threads``), and importing this module before torch sets ``OMP_WAIT_POLICY=PASSIVE``
unless it is set: on a shared machine spinning OpenMP threads are many times slower.
"""

from __future__ import annotations

import copy
import io
import math
import os

# OpenMP threads that spin while waiting for work collapse throughput when other processes
# share the cores (measured: 10 forward passes 13 s instead of 0.16 s at 2 threads on the
# loaded 2-core development machine). Only effective if torch is not imported yet, and
# only when the user has not chosen a policy.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage as ndi
from torch import nn

from bone_eval.detectors import MissingWeightsError
from bone_eval.image_input import check_spacing, rows_from_canonical, to_canonical

__all__ = [
    "GRID_SPACING",
    "INPUTS",
    "INPUT_SIZE",
    "MAX_TILE",
    "NORMALISATIONS",
    "WEIGHTS_FORMAT",
    "WEIGHTS_RESOURCE",
    "CNNDetector",
    "UNet",
    "UNetConfig",
    "WeightsNotFoundError",
    "check_inputs",
    "count_parameters",
    "create_detector",
    "default_device",
    "grid_shape",
    "load_model",
    "load_weights",
    "low_pass",
    "network_input",
    "normalise",
    "save_weights",
    "surface_from_probability",
]

#: (rows, columns) of the training frames.
INPUT_SIZE: tuple[int, int] = (256, 256)
#: (dx, dy), m: the pixel pitch the network runs at (the training frames': a 38.4 mm x
#: 40 mm linear frame at 256 x 256), unless the weights file says otherwise.
GRID_SPACING: tuple[float, float] = (1.5e-4, 1.5625e-4)
#: Largest (rows, columns) run in one pass; larger grids are tiled with overlap.
MAX_TILE: tuple[int, int] = (512, 512)
#: Input normalisations a weights file may name.
NORMALISATIONS = ("grey / 127.5 - 1", "percentile")
#: Input channels a network may take (:func:`network_input`): the normalised B-mode
#: frame and the classical detector's filter maps (:class:`bone_eval.detectors.BoneFeatures`:
#: local phase symmetry and the shadow test), as filter-layer-guided bone CNNs do.
INPUTS = ("image", "symmetry", "shadow")
#: Package-relative location of the shipped weights.
WEIGHTS_RESOURCE: tuple[str, str] = ("weights", "unet_bone.pt")
#: ``format`` entry of a weights file.
WEIGHTS_FORMAT = "usacq-bone-unet"
_WEIGHTS_VERSION = 1
_NORMS = ("batch", "group")


class WeightsNotFoundError(MissingWeightsError, FileNotFoundError):
    """The CNN weights file is missing (a ``MissingWeightsError`` and a ``FileNotFoundError``)."""


# --------------------------------------------------------------------------- model


@dataclass(frozen=True)
class UNetConfig:
    """Architecture of the bone U-Net.

    Attributes
    ----------
    channels : tuple of int
        Channels of the encoder levels (one pooling after each), shallow to deep.
    bottleneck : int
        Channels at the deepest level.
    stem_stride : {1, 2, 4}
        Stride of the first convolution; the logits are upsampled by the same factor.
    norm : {"batch", "group"}
        Normalisation after every 3 x 3 convolution (group norm: 4 channels per group).
    in_channels : int
        Input channels (:func:`network_input`).
    """

    channels: tuple[int, ...] = (8, 16, 32, 64)
    bottleneck: int = 128
    stem_stride: int = 2
    norm: str = "batch"
    in_channels: int = 1

    def __post_init__(self) -> None:
        ch = tuple(self.channels)
        if not ch or any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in ch):
            raise ValueError(f"channels: expected positive integers, got {self.channels!r}")
        object.__setattr__(self, "channels", ch)
        b = self.bottleneck
        if isinstance(b, bool) or not isinstance(b, int) or b < 1:
            raise ValueError(f"bottleneck: expected a positive integer, got {b!r}")
        if self.stem_stride not in (1, 2, 4):
            raise ValueError(f"stem_stride: expected 1, 2 or 4, got {self.stem_stride!r}")
        if self.norm not in _NORMS:
            raise ValueError(f"norm: expected one of {_NORMS}, got {self.norm!r}")
        c_in = self.in_channels
        if isinstance(c_in, bool) or not isinstance(c_in, int) or c_in < 1:
            raise ValueError(f"in_channels: expected a positive integer, got {c_in!r}")
        if self.norm == "group" and any(c % 4 for c in (*ch, b)):
            raise ValueError(f"norm: group norm needs channels divisible by 4, got {ch}, {b}")

    @property
    def multiple(self) -> int:
        """Input sizes must be multiples of this (stem stride x 2 ** levels)."""
        return int(self.stem_stride * 2 ** len(self.channels))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> UNetConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        known = {"channels", "bottleneck", "stem_stride", "norm", "in_channels"}
        extra = set(d) - known
        if extra:
            raise ValueError(f"model config: unknown key(s) {sorted(extra)}")
        kw = dict(d)
        if "channels" in kw:
            kw["channels"] = tuple(int(c) for c in kw["channels"])
        return cls(**kw)


def _norm(kind: str, c: int) -> nn.Module:
    return nn.BatchNorm2d(c) if kind == "batch" else nn.GroupNorm(max(c // 4, 1), c)


def _conv_block(cin: int, cout: int, norm: str, stride: int = 1) -> list[nn.Module]:
    return [
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        _norm(norm, cout),
        nn.ReLU(inplace=True),
    ]


def _double(cin: int, cout: int, norm: str) -> nn.Sequential:
    return nn.Sequential(*_conv_block(cin, cout, norm), *_conv_block(cout, cout, norm))


class UNet(nn.Module):
    """Bone-area U-Net: ``(B, C, H, W)`` inputs (:func:`network_input`) to ``(B, 1, H, W)`` logits.

    ``H`` and ``W`` must be multiples of :attr:`UNetConfig.multiple` (32 by default).
    """

    def __init__(self, config: UNetConfig | None = None) -> None:
        super().__init__()
        cfg = UNetConfig() if config is None else config
        if not isinstance(cfg, UNetConfig):
            raise ValueError(f"config: expected a UNetConfig, got {type(cfg).__name__}")
        self.config = cfg
        ch = cfg.channels
        if cfg.stem_stride > 1:
            self.stem: nn.Module = nn.Sequential(
                *_conv_block(cfg.in_channels, ch[0], cfg.norm, stride=cfg.stem_stride)
            )
            cin = ch[0]
        else:
            self.stem = nn.Identity()
            cin = cfg.in_channels
        self.down = nn.ModuleList()
        for c in ch:
            self.down.append(_double(cin, c, cfg.norm))
            cin = c
        self.mid = _double(cin, cfg.bottleneck, cfg.norm)
        self.up = nn.ModuleList()
        self.dec = nn.ModuleList()
        cin = cfg.bottleneck
        for c in reversed(ch):
            self.up.append(nn.ConvTranspose2d(cin, c, 2, stride=2))
            self.dec.append(_double(2 * c, c, cfg.norm))
            cin = c
        self.head = nn.Conv2d(ch[0], 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c = self.config.in_channels
        if x.ndim != 4 or x.shape[1] != c:
            raise ValueError(f"x: expected (B, {c}, H, W), got {tuple(x.shape)}")
        m = self.config.multiple
        if x.shape[2] % m or x.shape[3] % m:
            raise ValueError(f"x: H and W must be multiples of {m}, got {tuple(x.shape[2:])}")
        y = self.stem(x)
        skips = []
        for block in self.down:
            y = block(y)
            skips.append(y)
            y = F.max_pool2d(y, 2)
        y = self.mid(y)
        for up, block, skip in zip(self.up, self.dec, reversed(skips), strict=True):
            y = block(torch.cat([up(y), skip], dim=1))
        y = self.head(y)
        if self.config.stem_stride > 1:
            y = F.interpolate(y, size=x.shape[2:], mode="bilinear", align_corners=False)
        return y

    def fused(self) -> UNet:
        """An eval-mode copy with every batch norm folded into its convolution."""
        model = copy.deepcopy(self).eval()
        if model.config.norm != "batch":
            return model
        for seq in model.modules():
            if not isinstance(seq, nn.Sequential):
                continue
            mods = list(seq.children())
            for i in range(len(mods) - 1):
                conv, bn = mods[i], mods[i + 1]
                if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                    seq[i] = torch.nn.utils.fusion.fuse_conv_bn_eval(conv, bn)
                    seq[i + 1] = nn.Identity()
        return model


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return int(sum(p.numel() for p in model.parameters() if p.requires_grad))


def normalise(images: ArrayLike | torch.Tensor, mode: str = "grey / 127.5 - 1") -> torch.Tensor:
    """``(N, H, W)`` or ``(H, W)`` grey frames (uint8, 0..255) to ``(N, 1, H, W)`` float32.

    ``mode`` ``"grey / 127.5 - 1"``: black is -1 and white +1. ``"percentile"``: per
    frame, the 1st percentile of the grey level maps to -1 and the 99.5th to +1 (values
    beyond are kept, not clipped), so a gain or a display range other than the training
    frames' does not move the input.
    """
    t = images if isinstance(images, torch.Tensor) else torch.from_numpy(np.asarray(images))
    if t.ndim == 2:
        t = t[None]
    if t.ndim != 3:
        raise ValueError(f"images: expected (N, H, W) or (H, W), got shape {tuple(t.shape)}")
    x = t.to(torch.float32)
    lo, span = _normalisation(x, mode, grey_levels=t.dtype == torch.uint8)
    return (2.0 * (x - lo) / span - 1.0)[:, None]


def _normalisation(
    x: torch.Tensor, mode: str, grey_levels: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-frame ``(low, span)`` of ``(N, H, W)`` grey levels: low -> -1, low + span -> 1.

    ``grey_levels``: ``x`` holds whole grey levels 0-255 (uint8 frames), so the
    percentiles come from histograms (:func:`_grey_quantiles`, the same values).
    """
    n = x.shape[0]
    if mode == "grey / 127.5 - 1":
        return torch.zeros(n, 1, 1), torch.full((n, 1, 1), 255.0)
    if mode != "percentile":
        raise ValueError(f"normalisation: expected one of {NORMALISATIONS}, got {mode!r}")
    flat = x.reshape(n, -1)
    if grey_levels:
        lo, hi = (v[:, None, None] for v in _grey_quantiles(flat, _PERCENTILES))
    else:  # e.g. augmented training frames, which are not whole grey levels
        q = torch.quantile(flat, torch.tensor(_PERCENTILES, dtype=torch.float32), dim=1)
        lo, hi = q[0][:, None, None], q[1][:, None, None]
    return lo, torch.clamp(hi - lo, min=8.0)  # a blank frame stays blank, not amplified noise


_PERCENTILES = (0.01, 0.995)


def _grey_quantiles(flat: torch.Tensor, qs: tuple[float, ...]) -> list[torch.Tensor]:
    """``torch.quantile(flat, q, dim=1)`` (linear interpolation) of whole grey levels 0-255.

    From each row's histogram instead of a sort: the order statistics either side of
    ``q (N - 1)`` are the first grey levels whose cumulative count passes their ranks, so
    the result is the same, a few times faster than the sort on a 256 x 256 frame.
    """
    n, size = flat.shape
    idx = flat.to(torch.int64) + 256 * torch.arange(n)[:, None]
    cum = torch.bincount(idx.reshape(-1), minlength=256 * n).reshape(n, 256).cumsum(1)
    out = []
    for q in qs:
        pos = torch.tensor(q, dtype=torch.float32) * (size - 1)
        k = int(torch.floor(pos))
        frac = pos - k
        ranks = torch.tensor([[k, min(k + 1, size - 1)]], dtype=torch.int64).expand(n, 2)
        v = torch.searchsorted(cum, ranks.contiguous(), right=True).to(torch.float32)
        out.append(v[:, 0] + frac * (v[:, 1] - v[:, 0]))
    return out


def check_inputs(inputs: object) -> tuple[str, ...]:
    """Validated input channel names: ``"image"`` first, then any of :data:`INPUTS`."""
    names = tuple(inputs) if isinstance(inputs, list | tuple) else ()
    if (not names or names[0] != "image" or len(set(names)) != len(names)
            or any(n not in INPUTS for n in names)):
        raise ValueError(
            f"inputs: expected 'image' first, then distinct names among {INPUTS}, got {inputs!r}"
        )
    return names


def low_pass(
    grey: torch.Tensor, sigma_mm: float, spacing: tuple[float, float] = GRID_SPACING
) -> torch.Tensor:
    """``(N, H, W)`` grey frames low-passed by a Gaussian of ``sigma_mm`` (mm, both axes).

    The network's input filter (weights' ``input_blur_mm``): detail finer than the
    standard deviation (speckle sampled at the pixel pitch, a probe's fine PSF) is taken
    off the frame before the normalisation, in training and at inference alike. Separable,
    replicated edges, rounded to whole grey levels (the detector's normalisation counts
    them); ``sigma_mm <= 0`` returns the frames unchanged.
    """
    if not sigma_mm > 0:
        return grey
    x = grey.to(torch.float32)[:, None]
    for axis, pitch in ((3, spacing[0]), (2, spacing[1])):
        s = float(sigma_mm) * 1e-3 / float(pitch)
        r = max(int(math.ceil(3.0 * s)), 1)
        k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=torch.float32) / s) ** 2)
        k = k / k.sum()
        if axis == 3:
            x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1))
        else:
            x = F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1))
    return torch.round(x[:, 0]).clamp(0.0, 255.0)


def network_input(
    grey: ArrayLike | torch.Tensor,
    normalisation: str = "grey / 127.5 - 1",
    inputs: tuple[str, ...] = ("image",),
    spacing: tuple[float, float] = GRID_SPACING,
) -> torch.Tensor:
    """The network's input of ``(N, H, W)`` grey frames (0..255) on its grid: ``(N, C, H, W)``.

    Channel 0 is the frame normalised by ``normalisation`` (:func:`normalise`); the
    others are the classical detector's filter maps of the same frame
    (:meth:`bone_eval.detectors.ClassicalDetector.features` at ``spacing``, its default
    settings), mapped from [0, 1] to [-1, 1]: ``"symmetry"``, the local phase symmetry
    of a bright ridge, and ``"shadow"``, the drop of the echo below a pixel against
    above it. Both are contrast-invariant descriptions of a bone surface, the inputs of
    filter-layer-guided bone CNNs (Alsinan, Patel and Hacihaliloglu, IJCARS 2019: the
    B-mode and its local phase image; Wang et al., IJCARS 2020: local phase tensor
    guidance for segmentation across ultrasound machines).
    """
    names = check_inputs(inputs)
    x = normalise(grey, normalisation)
    if len(names) == 1:
        return x
    return torch.cat([x, _filter_maps(grey, names[1:], spacing)], dim=1)


def _filter_maps(
    grey: ArrayLike | torch.Tensor, names: tuple[str, ...], spacing: tuple[float, float]
) -> torch.Tensor:
    """``(N, len(names), H, W)`` filter maps of :func:`network_input` in [-1, 1]."""
    from bone_eval.detectors import ClassicalDetector

    det = ClassicalDetector()
    g = grey if isinstance(grey, torch.Tensor) else torch.from_numpy(np.asarray(grey))
    frames = g.reshape(-1, *g.shape[-2:]).to(torch.float32).numpy() / 255.0
    maps = np.empty((frames.shape[0], len(names), *frames.shape[1:]), dtype=np.float32)
    for i, f in enumerate(frames):
        feat = det.features(np.clip(f, 0.0, 1.0), spacing)
        for k, name in enumerate(names):
            maps[i, k] = getattr(feat, name)
    return torch.from_numpy(2.0 * maps - 1.0)


# --------------------------------------------------------------------------- weights


def _resource_path() -> Any:
    return resources.files("bone_eval").joinpath(*WEIGHTS_RESOURCE)


def save_weights(
    path: str | os.PathLike[str],
    model: UNet,
    *,
    threshold: float = 0.5,
    summary: Mapping[str, Any] | None = None,
    grid_spacing: tuple[float, float] = GRID_SPACING,
    normalisation: str = "grey / 127.5 - 1",
    inputs: tuple[str, ...] = ("image",),
    input_blur_mm: float = 0.0,
) -> Path:
    """Write a weights file (float32 state dict + configuration) readable by :func:`load_weights`.

    Parameters
    ----------
    path : path
    model : UNet
        Saved unfused (batch norm as trained).
    threshold : float
        Default probability threshold of the surface extraction.
    summary : mapping, optional
        JSON-like training summary (numbers, strings, lists, dicts) stored alongside.
    grid_spacing : (dx, dy), m
        Pixel pitch of the training frames: the detector resamples every frame to it.
    normalisation : str
        One of :data:`NORMALISATIONS`, as the network was trained.
    inputs : tuple of str
        Input channels (:func:`network_input`), as many as the model's ``in_channels``.
    input_blur_mm : float
        The input filter the network was trained with (:func:`low_pass`; 0: none).
    """
    if not (math.isfinite(input_blur_mm) and 0.0 <= input_blur_mm <= 2.0):
        raise ValueError(f"input_blur_mm: expected 0 .. 2 mm, got {input_blur_mm!r}")
    if normalisation not in NORMALISATIONS:
        raise ValueError(f"normalisation: expected one of {NORMALISATIONS}, got {normalisation!r}")
    grid = check_spacing(grid_spacing, name="grid_spacing")
    if not isinstance(model, UNet):
        raise ValueError(f"model: expected a UNet, got {type(model).__name__}")
    names = check_inputs(inputs)
    if len(names) != model.config.in_channels:
        raise ValueError(
            f"inputs: {len(names)} channels {names} for a model of {model.config.in_channels}"
        )
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu", torch.float32).clone() for k, v in model.state_dict().items()}
    payload = {
        "format": WEIGHTS_FORMAT,
        "version": _WEIGHTS_VERSION,
        "config": model.config.to_dict(),
        "input_size": list(INPUT_SIZE),
        "normalisation": normalisation,
        "inputs": list(names),
        "input_blur_mm": float(input_blur_mm),
        "grid_spacing": [float(grid[0]), float(grid[1])],
        "threshold": float(threshold),
        "state_dict": state,
        "summary": dict(summary or {}),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    out.write_bytes(buf.getvalue())
    return out


def load_weights(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Read a weights file (default: the shipped ``bone_eval/weights/unet_bone.pt``).

    Raises
    ------
    WeightsNotFoundError
        The file does not exist (the message names it and how to build it).
    ValueError
        The file is not a bone U-Net weights file of a known version.
    """
    if path is None:
        res = _resource_path()
        where = str(res)
        if not res.is_file():
            raise WeightsNotFoundError(
                f"CNN weights not found at {where} (package resource "
                f"bone_eval/{'/'.join(WEIGHTS_RESOURCE)}); build them with "
                "`python -m usacq.train_cnn --out bone_eval/weights/unet_bone.pt` "
                "or reinstall the package"
            )
        data = res.read_bytes()
    else:
        p = Path(path)
        where = str(p)
        if not p.is_file():
            raise WeightsNotFoundError(
                f"CNN weights not found at {where}; build them with "
                f"`python -m usacq.train_cnn --out {where}`"
            )
        data = p.read_bytes()
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
        raise ValueError(f"{where}: not a readable torch weights file ({exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != WEIGHTS_FORMAT:
        raise ValueError(f"{where}: not a bone U-Net weights file (format {WEIGHTS_FORMAT!r})")
    if payload.get("version") != _WEIGHTS_VERSION:
        raise ValueError(
            f"{where}: weights version {payload.get('version')!r}, expected {_WEIGHTS_VERSION}"
        )
    return payload


def load_model(path: str | os.PathLike[str] | None = None, fuse: bool = True) -> UNet:
    """The trained U-Net in eval mode on the CPU (batch norm folded when ``fuse``)."""
    payload = load_weights(path)
    model = UNet(UNetConfig.from_dict(payload["config"]))
    model.load_state_dict({k: v.to(torch.float32) for k, v in payload["state_dict"].items()})
    model.eval()
    return model.fused() if fuse else model


def default_device() -> str:
    """``"cuda"`` when a CUDA device is available, else ``"cpu"``."""
    return "cuda" if torch.cuda.is_available() else "cpu"


# --------------------------------------------------------------------------- post-processing


def surface_from_probability(
    probability: ArrayLike,
    threshold: float = 0.5,
    min_area: int = 30,
    rel_area: float = 0.2,
    smooth_columns: int = 0,
) -> NDArray[np.float64]:
    """Bone surface curve of a bone-area probability map, one row per column.

    1. ``probability >= threshold`` is the segmented bone area; its 8-connected regions
       are kept when their area is at least ``min_area`` pixels and ``rel_area`` times
       the largest region's (so a second bone in view survives, speckle blobs do not).
    2. In each column, the first (shallowest) run of kept pixels is the bone band; the
       surface row is the probability-weighted mean row of that run: the annotated band
       is centred on the surface, so its centre of mass is the surface.
    3. Columns without a kept pixel (all probabilities below ``threshold`` among them)
       are ``nan``; ``smooth_columns > 1`` applies a running median of that many
       columns within each run of finite columns.

    Parameters
    ----------
    probability : (H, W) float in [0, 1]
    threshold : float in (0, 1)
    min_area : int, pixels
    rel_area : float in [0, 1]
    smooth_columns : int
        0 or 1 for none.

    Returns
    -------
    (W,) float64
        Fractional rows (pixel-centre convention: row ``r`` is the centre of pixel row
        ``r``), ``nan`` where no bone.
    """
    p = np.asarray(probability, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] < 1 or p.shape[1] < 1:
        raise ValueError(f"probability: expected an (H, W) map, got shape {p.shape}")
    if not np.all(np.isfinite(p)) or p.min() < 0 or p.max() > 1:
        raise ValueError("probability: expected finite values in [0, 1]")
    if not (isinstance(threshold, int | float) and 0 < threshold < 1):
        raise ValueError(f"threshold: expected a number in (0, 1), got {threshold!r}")
    if isinstance(min_area, bool) or not isinstance(min_area, int | np.integer) or min_area < 1:
        raise ValueError(f"min_area: expected an integer >= 1 pixel, got {min_area!r}")
    if not (isinstance(rel_area, int | float) and 0 <= rel_area <= 1):
        raise ValueError(f"rel_area: expected a number in [0, 1], got {rel_area!r}")
    if (
        isinstance(smooth_columns, bool)
        or not isinstance(smooth_columns, int | np.integer)
        or smooth_columns < 0
    ):
        raise ValueError(f"smooth_columns: expected an integer >= 0, got {smooth_columns!r}")
    h, w = p.shape
    out = np.full(w, np.nan)
    seg = p >= threshold
    if not seg.any():
        return out
    labels, n = ndi.label(seg, structure=np.ones((3, 3), dtype=bool))
    areas = np.bincount(labels.ravel(), minlength=n + 1)
    areas[0] = 0
    keep_id = areas >= max(float(min_area), rel_area * float(areas.max()))
    keep_id[0] = False
    keep = keep_id[labels]
    has = keep.any(axis=0)
    if not has.any():
        return out
    rr = np.arange(h)[:, None]
    first = np.argmax(keep, axis=0)
    after = (~keep) & (rr > first[None, :])
    end = np.where(after.any(axis=0), np.argmax(after, axis=0), h)
    run = (rr >= first[None, :]) & (rr < end[None, :]) & has[None, :]
    wgt = np.where(run, p, 0.0)
    tot = wgt.sum(axis=0)
    ok = has & (tot > 0)
    out[ok] = (wgt * rr).sum(axis=0)[ok] / tot[ok]
    if smooth_columns > 1:
        out = _running_median(out, int(smooth_columns))
    return out


def _running_median(rows: NDArray[np.float64], k: int) -> NDArray[np.float64]:
    on = np.isfinite(rows)
    edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    out = rows.copy()
    for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
        out[a:b] = ndi.median_filter(rows[a:b], size=min(k, b - a), mode="nearest")
    return out


def _resample_rows(rows: NDArray[np.float64], width: int, row_scale: float) -> NDArray[np.float64]:
    """Rows found at the model's width mapped onto ``width`` columns (pixel centres)."""
    wm = rows.shape[0]
    r = (rows + 0.5) * row_scale - 0.5
    if width == wm:
        return r
    x = (np.arange(width) + 0.5) * (wm / width) - 0.5
    i0 = np.clip(np.floor(x).astype(np.int64), 0, wm - 1)
    i1 = np.clip(i0 + 1, 0, wm - 1)
    f = np.clip(x - i0, 0.0, 1.0)
    lin = (1 - f) * r[i0] + f * r[i1]
    near = r[np.clip(np.rint(x).astype(np.int64), 0, wm - 1)]
    return np.where(np.isfinite(lin), lin, near)


# --------------------------------------------------------------------------- detector


def _as_frames(images: ArrayLike, name: str) -> NDArray[np.uint8]:
    arr = np.asarray(images)
    if arr.ndim != 3 or arr.shape[1] < 8 or arr.shape[2] < 2:
        raise ValueError(f"{name}: expected (N, H, W) B-mode frames, H >= 8, got {arr.shape}")
    if arr.dtype == np.uint8:
        return arr
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)) or arr.min() < 0 or arr.max() > 1:
            raise ValueError(f"{name}: a float image must be finite within [0, 1]")
        return np.clip(np.rint(arr * 255.0), 0, 255).astype(np.uint8)
    raise ValueError(f"{name}: expected uint8 (or float in [0, 1]), got dtype {arr.dtype}")


def grid_shape(
    shape: tuple[int, int], spacing: tuple[float, float], grid: tuple[float, float]
) -> tuple[int, int]:
    """(rows, columns) of an ``(H, W)`` frame at ``spacing`` resampled to ``grid`` (m)."""
    h, w = shape
    return (
        max(int(round(h * spacing[1] / grid[1])), 1),
        max(int(round(w * spacing[0] / grid[0])), 1),
    )


def _tiles(n: int, size: int, overlap: int) -> list[int]:
    """Origins of tiles of ``size`` covering ``n`` (``size`` >= n: one tile at 0)."""
    if n <= size:
        return [0]
    step = size - overlap
    starts = list(range(0, n - size, step))
    starts.append(n - size)
    return starts


class CNNDetector:
    """U-Net bone detector (the :class:`bone_eval.detectors.Detector` protocol).

    Frames are resampled by their spacing to the network's grid (:data:`GRID_SPACING`,
    or the one stored with the weights), padded to a multiple of the network's stride
    and tiled when larger than :data:`MAX_TILE` (module docstring).

    Parameters
    ----------
    device : str or torch.device, optional
        Default ``"cuda"`` when available, else ``"cpu"``.
    weights : path, optional
        A weights file; default the shipped one.
    threshold : float, optional
        Probability threshold of the surface extraction (default: the one stored with
        the weights, 0.5).
    batch_size : int
        Frames per forward pass in :meth:`detect_batch`.
    num_threads : int or None
        ``torch.set_num_threads`` on the CPU (process-wide); ``None`` leaves it.
    min_area, rel_area, smooth_columns
        :func:`surface_from_probability` (``min_area`` in pixels of the network's grid).
    channels_last : bool
        Run the convolutions in channels-last memory format (oneDNN's native layout:
        faster on the CPU in most runs of ``benchmarks/bone_cnn.py``).

    Raises
    ------
    WeightsNotFoundError
        No weights file (see :func:`load_weights`).
    """

    name = "cnn"

    def __init__(
        self,
        device: str | torch.device | None = None,
        weights: str | os.PathLike[str] | None = None,
        threshold: float | None = None,
        batch_size: int = 16,
        num_threads: int | None = 2,
        min_area: int = 30,
        rel_area: float = 0.2,
        smooth_columns: int = 0,
        channels_last: bool = True,
    ) -> None:
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size: expected an integer >= 1, got {batch_size!r}")
        if num_threads is not None and (
            isinstance(num_threads, bool) or not isinstance(num_threads, int) or num_threads < 1
        ):
            raise ValueError(f"num_threads: expected an integer >= 1 or None, got {num_threads!r}")
        payload = load_weights(weights)
        self.device = torch.device(default_device() if device is None else device)
        if self.device.type == "cpu" and num_threads is not None:
            torch.set_num_threads(num_threads)
        model = UNet(UNetConfig.from_dict(payload["config"]))
        model.load_state_dict({k: v.to(torch.float32) for k, v in payload["state_dict"].items()})
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        self.model = model.eval().fused().to(self.device)
        if channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.multiple = model.config.multiple
        self.grid_spacing = check_spacing(
            payload.get("grid_spacing", GRID_SPACING), name="weights grid_spacing"
        )
        self.normalisation = str(payload.get("normalisation", "grey / 127.5 - 1"))
        if self.normalisation not in NORMALISATIONS:
            raise ValueError(f"weights: unknown normalisation {self.normalisation!r}")
        try:
            self.inputs = check_inputs(payload.get("inputs", ["image"]))
        except ValueError as exc:
            raise ValueError(f"weights: {exc}") from None
        if len(self.inputs) != model.config.in_channels:
            raise ValueError(
                f"weights: inputs {self.inputs} for a model of {model.config.in_channels} channels"
            )
        blur = payload.get("input_blur_mm", 0.0)
        if isinstance(blur, bool) or not isinstance(blur, int | float) or not (
            math.isfinite(blur) and 0.0 <= blur <= 2.0
        ):
            raise ValueError(f"weights: input_blur_mm {blur!r}, expected 0 .. 2 mm")
        self.input_blur_mm = float(blur)
        th = float(payload.get("threshold", 0.5)) if threshold is None else threshold
        self.threshold = th
        self.batch_size = batch_size
        self.min_area = min_area
        self.rel_area = rel_area
        self.smooth_columns = smooth_columns
        self.summary: dict[str, Any] = dict(payload.get("summary", {}))
        surface_from_probability(np.zeros((4, 4)), th, min_area, rel_area, smooth_columns)

    def __repr__(self) -> str:
        return (
            f"CNNDetector(device={str(self.device)!r}, threshold={self.threshold}, "
            f"batch_size={self.batch_size})"
        )

    def _spacing(self, spacing: ArrayLike | None, frames: NDArray[np.uint8]) -> tuple[float, float]:
        if spacing is None:
            raise ValueError(
                "spacing: (dx, dy) in m is required: the network runs on a "
                f"{self.grid_spacing[0] * 1e3:g} x {self.grid_spacing[1] * 1e3:g} mm grid and "
                "resamples every frame to it"
            )
        return check_spacing(spacing, frames[frames.shape[0] // 2])

    def _to_grid(
        self, frames: NDArray[np.uint8], spacing: tuple[float, float]
    ) -> NDArray[np.uint8]:
        """Frames resampled to the network's grid, ``(N, h, w)`` (not padded)."""
        h, w = grid_shape(frames.shape[1:], spacing, self.grid_spacing)  # type: ignore[arg-type]
        if (h, w) == frames.shape[1:]:
            return np.ascontiguousarray(frames)
        shrink = h <= frames.shape[1] and w <= frames.shape[2]
        interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
        return np.stack([cv2.resize(f, (w, h), interpolation=interp) for f in frames])

    def _forward(self, grid: NDArray[np.uint8]) -> NDArray[np.float32]:
        """Probabilities of frames on the grid, same ``(N, h, w)``: padded and tiled."""
        n, h, w = grid.shape
        m = self.multiple
        th = min(-(-h // m) * m, MAX_TILE[0])
        tw = min(-(-w // m) * m, MAX_TILE[1])
        ph, pw = max(h, th), max(w, tw)
        g = torch.from_numpy(np.ascontiguousarray(grid)).to(torch.float32)
        lo, span = _normalisation(g, self.normalisation, grey_levels=True)
        # padding is "no echo": grey level 0 in each frame's normalisation, no feature
        c = len(self.inputs)
        x_all = torch.full((n, c, ph, pw), -1.0)
        x_all[:, 0] = (-2.0 * lo / span - 1.0).expand(n, ph, pw)
        x_all[:, 0, :h, :w] = 2.0 * (g - lo) / span - 1.0
        if c > 1:
            x_all[:, 1:, :h, :w] = _filter_maps(grid, self.inputs[1:], self.grid_spacing)
        acc = np.zeros((n, ph, pw), dtype=np.float32)
        cnt = np.zeros((ph, pw), dtype=np.float32)
        overlap = 64
        with torch.inference_mode():
            for r0 in _tiles(ph, th, overlap):
                for c0 in _tiles(pw, tw, overlap):
                    for a in range(0, n, self.batch_size):
                        x = x_all[a : a + self.batch_size, :, r0 : r0 + th, c0 : c0 + tw]
                        x = x.contiguous().to(self.device, memory_format=self.memory_format)
                        p = torch.sigmoid(self.model(x))[:, 0].float().cpu().numpy()
                        acc[a : a + p.shape[0], r0 : r0 + th, c0 : c0 + tw] += p
                    cnt[r0 : r0 + th, c0 : c0 + tw] += 1.0
        return np.asarray((acc / cnt)[:, :h, :w], dtype=np.float32)

    def _probability(
        self, frames: NDArray[np.uint8], spacing: tuple[float, float]
    ) -> NDArray[np.float32]:
        """Probabilities on the network's grid, ``(N, h, w)``."""
        grid = self._to_grid(frames, spacing)
        if self.input_blur_mm > 0:
            g = low_pass(torch.from_numpy(grid), self.input_blur_mm, self.grid_spacing)
            grid = g.to(torch.uint8).numpy()
        return self._forward(grid)

    def predict_proba(
        self, images: ArrayLike, spacing: ArrayLike | None = None, *, orientation: str = "MF"
    ) -> NDArray[np.float32]:
        """Bone-area probability of ``(N, H, W)`` (or one ``(H, W)``) frames, same size."""
        arr = np.asarray(images)
        single = arr.ndim == 2
        frames = _as_frames(arr[None] if single else arr, "images")
        sp = self._spacing(spacing, frames)
        canon = np.ascontiguousarray(to_canonical(frames, orientation))
        prob = self._probability(canon, sp)
        h, w = frames.shape[1:]
        if (h, w) != prob.shape[1:]:
            prob = np.stack([cv2.resize(q, (w, h), interpolation=cv2.INTER_LINEAR) for q in prob])
        prob = np.ascontiguousarray(to_canonical(prob, orientation), dtype=np.float32)
        return prob[0] if single else prob

    def detect_batch(
        self, images: ArrayLike, spacing: ArrayLike | None = None, *, orientation: str = "MF"
    ) -> NDArray[np.float64]:
        """Surface rows of ``(N, H, W)`` frames: ``(N, W)`` float, ``nan`` = no bone.

        ``spacing`` (dx, dy) in m, required (checked:
        :func:`bone_eval.image_input.check_spacing`); ``orientation`` the frames' PLUS
        ``UltrasoundImageOrientation`` (flipped to ``MF`` for the network, the rows
        mapped back). ``spacing`` may also be ``(N, 2)``, one per frame (frames of
        equal spacing run together).
        """
        frames = _as_frames(images, "images")
        per = None if spacing is None else np.asarray(spacing, dtype=np.float64)
        if per is not None and per.ndim == 2:
            if per.shape != (frames.shape[0], 2):
                raise ValueError(
                    f"spacing: expected (dx, dy) or one per frame {(frames.shape[0], 2)}, "
                    f"got shape {per.shape}"
                )
            out = np.empty((frames.shape[0], frames.shape[2]), dtype=np.float64)
            for key in np.unique(per, axis=0):
                sel = np.flatnonzero(np.all(per == key, axis=1))
                out[sel] = self.detect_batch(frames[sel], tuple(key), orientation=orientation)
            return out
        sp = self._spacing(spacing, frames)
        canon = np.ascontiguousarray(to_canonical(frames, orientation))
        prob = self._probability(canon, sp)
        n, h, w = frames.shape
        scale = h / prob.shape[1]
        out = np.empty((n, w), dtype=np.float64)
        for i in range(n):
            rows = surface_from_probability(
                prob[i], self.threshold, self.min_area, self.rel_area, self.smooth_columns
            )
            out[i] = _resample_rows(rows, w, scale)
        return rows_from_canonical(out, h, orientation)

    def detect(
        self, image: ArrayLike, spacing: ArrayLike | None = None, *, orientation: str = "MF"
    ) -> NDArray[np.float64]:
        """Surface rows of one ``(H, W)`` frame: ``(W,)`` float, ``nan`` = no bone."""
        arr = np.asarray(image)
        if arr.ndim != 2:
            raise ValueError(f"image: expected an (H, W) B-mode frame, got shape {arr.shape}")
        return self.detect_batch(arr[None], spacing, orientation=orientation)[0]


def create_detector(**kwargs: Any) -> CNNDetector:
    """``CNNDetector(**kwargs)``: the factory ``bone_eval.detectors.get_detector("cnn")`` uses."""
    return CNNDetector(**kwargs)
