"""The SVBRDF auto-encoder: a fully convolutional E(maps) -> z (1/8 resolution), D(z) -> maps.

Maps travel as one tensor ``(B, 10, H, W)`` with the channel order

    ``[n_d x, n_d y, n_d z, k_d r, k_d g, k_d b, alpha, k_s r, k_s g, k_s b]``

(:data:`MAP_CHANNELS`), in the local frame C(p) of :mod:`mi_svbrdf.synth.materials` (x along
+column, y along -row, z out of the surface). ``H`` and ``W`` are any multiples of 8. The
decoder's output is valid by construction:

* ``n_d = normalize(p, q, 1)`` from two raw channels (a unit vector with z > 0);
* ``k_d = sigmoid(a)`` and ``k_s = (1 - k_d) * sigmoid(b)`` (both in [0, 1], k_d + k_s <= 1);
* ``alpha = 0.02 + 0.98 * sigmoid(c)``.

The networks run in ``torch.channels_last`` memory format (faster convolutions on CPU); inputs
in either format are accepted and outputs come back channels_last (use ``.contiguous()`` for a
channel-major copy).
"""
from __future__ import annotations

import math

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

from ..model import ALPHA_MAX, ALPHA_MIN

#: Channel layout of a maps tensor: name -> slice.
MAP_CHANNELS = {"detail_normal": slice(0, 3), "diffuse": slice(3, 6), "roughness": slice(6, 7),
                "specular": slice(7, 10)}
N_MAP_CHANNELS = 10
#: The shipped weights, loaded by :func:`load_prior` by default (the v1 decoder; see MODEL_CARD.md).
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "prior.pt"
#: The v2 decoder's weights, trained on the 8 families (faster latent iterations, slightly weaker
#: reconstructions than the default: MODEL_CARD.md), for ``--prior``.
V2_WEIGHTS = Path(__file__).resolve().parent / "weights" / "prior_v2.pt"
#: The v2 decoder's weights trained on the compositional mix (weaker than :data:`V2_WEIGHTS`:
#: MODEL_CARD.md), for ``--prior``.
V2_MIX_WEIGHTS = Path(__file__).resolve().parent / "weights" / "prior_v2_mix.pt"


@dataclass
class AEConfig:
    """Architecture of :class:`SVBRDFAutoencoder`."""

    latent_channels: int = 32
    """Channels of the latent z (at 1/8 of the map resolution)."""
    widths: tuple[int, int, int] = (32, 64, 128)
    """Feature channels at 1/2, 1/4 and 1/8 resolution. No convolution runs at full resolution:
    the encoder starts with a 4x4 space-to-depth and the decoder ends with a 2x2 depth-to-space."""
    blocks: int = 1
    """Residual blocks per resolution level (1/4 and 1/8 in the encoder; 1/8, 1/4, 1/2 in the
    decoder)."""
    arch: str = "v1"
    """Decoder layout. ``"v1"``: levels at 1/8, 1/4 and 1/2, then a 3x3 conv and a 2x
    depth-to-space to full resolution (the first shipped prior). ``"v2"``: levels at 1/8 and 1/4
    only; the last conv emits a 4x4 block of raw maps per 1/4 cell, and the linear patch code is
    added in the same layout, so no tensor at or near full resolution is ever formed when only
    some pixels are needed (:meth:`SVBRDFAutoencoder.decode_rows`). With ``widths[0] > 0`` v2
    also has a level at 1/2 (``widths[0]`` channels) and emits 2x2 blocks per 1/2 cell;
    ``widths[0] = 0`` (the shipped v2) has none."""
    decoder_blocks8: int = -1
    """Residual blocks at 1/8 in the decoder (-1: ``blocks``). Cheap: the 1/8 level has 1/16 of the
    pixels of the 1/2 level."""
    out_kernel: int = 3
    """Kernel size (1 or 3) of the decoder's last conv."""

    def __post_init__(self):
        self.widths = tuple(int(w) for w in self.widths)
        if self.arch not in ("v1", "v2"):
            raise ValueError(f"AEConfig.arch must be 'v1' or 'v2', got {self.arch!r}")
        lo = 0 if self.arch == "v2" else 1
        if len(self.widths) != 3 or min(self.widths[1:]) < 1 or self.widths[0] < lo:
            raise ValueError(f"AEConfig.widths must be 3 positive ints, got {self.widths}")
        if self.latent_channels < 1 or self.blocks < 0 or self.decoder_blocks8 < -1:
            raise ValueError(f"AEConfig: latent_channels >= 1, blocks >= 0 and decoder_blocks8 >= -1 "
                             f"needed, got {self.latent_channels}, {self.blocks}, {self.decoder_blocks8}")
        if self.out_kernel not in (1, 3):
            raise ValueError(f"AEConfig.out_kernel must be 1 or 3, got {self.out_kernel}")

    @property
    def sub_pixels(self) -> int:
        """v2: the side of the block of output pixels each cell of the decoder's last conv emits
        (4 at 1/4 resolution; 2 when ``widths[0] > 0`` adds a level at 1/2)."""
        return 2 if self.widths[0] else 4

    @property
    def blocks8(self) -> int:
        """Residual blocks at 1/8 in the decoder."""
        return self.blocks if self.decoder_blocks8 < 0 else self.decoder_blocks8


#: The architecture new priors are trained with (``train-prior``); :class:`AEConfig`'s own
#: defaults stay those of the first shipped prior, so old checkpoints load unchanged.
V2_CONFIG = dict(arch="v2", widths=(0, 48, 96), blocks=1, decoder_blocks8=1, out_kernel=1)


class _ResBlock(nn.Module):
    """x + conv(act(conv(act(x)))), the second conv initialised small."""

    def __init__(self, c: int):
        super().__init__()
        self.c1 = nn.Conv2d(c, c, 3, padding=1)
        self.c2 = nn.Conv2d(c, c, 3, padding=1)
        with torch.no_grad():
            self.c2.weight.mul_(0.2)

    def forward(self, x):
        return x + self.c2(F.silu(self.c1(F.silu(x))))


def _level(c: int, blocks: int):
    return nn.Sequential(*[_ResBlock(c) for _ in range(blocks)])


def _up(cin: int, cout: int, blocks: int) -> list:
    """One decoder step up: SiLU, a 1x1 conv to 4 * ``cout``, a 2x depth-to-space, and the new
    level's residual blocks (a list, spliced into the decoder's Sequential so that its module
    indices, and the shipped checkpoints' keys, stay as they were)."""
    return [nn.SiLU(), nn.Conv2d(cin, 4 * cout, 1), nn.PixelShuffle(2), _level(cout, blocks)]


def normalize_input(maps: torch.Tensor) -> torch.Tensor:
    """Map a valid maps tensor to roughly zero-mean, unit-scale encoder features (10 channels):
    normal slopes (x/z, y/z), n_d z, albedos, log-alpha."""
    n = maps[:, 0:3]
    nz = n[:, 2:3].clamp_min(0.05)
    slopes = (n[:, 0:2] / nz).clamp(-4, 4)
    kd = maps[:, 3:6] * 2 - 1
    la = (torch.log(maps[:, 6:7].clamp(ALPHA_MIN, ALPHA_MAX)) + 2.0) / 1.2
    ks = maps[:, 7:10] * 4 - 1
    return torch.cat([slopes * 2, (nz - 0.9) * 5, kd, la, ks], 1)


def activate(raw: torch.Tensor) -> torch.Tensor:
    """The decoder's last step: 10 raw channels to valid maps (see the module docstring)."""
    pq = raw[:, 0:2]
    n = torch.cat([pq, torch.ones_like(raw[:, 0:1])], 1)
    n = n * torch.rsqrt((n * n).sum(1, keepdim=True))     # ≥ 1: the z component is 1
    kd = torch.sigmoid(raw[:, 3:6])
    alpha = ALPHA_MIN + (ALPHA_MAX - ALPHA_MIN) * torch.sigmoid(raw[:, 6:7])
    ks = (1 - kd) * torch.sigmoid(raw[:, 7:10])
    return torch.cat([n, kd, alpha, ks], 1)


def activate_rows(raw: torch.Tensor) -> torch.Tensor:
    """:func:`activate` for pixel rows ``(P, 10)`` (the layout the renderer bridge takes)."""
    pq = raw[:, 0:2]
    inv = torch.rsqrt(1 + (pq * pq).sum(1, keepdim=True))
    s = torch.sigmoid(raw[:, 3:10])
    kd = s[:, 0:3]
    alpha = ALPHA_MIN + (ALPHA_MAX - ALPHA_MIN) * s[:, 3:4]
    return torch.cat([pq * inv, inv, kd, alpha, (1 - kd) * s[:, 4:7]], 1)


def _v2_patch_order() -> np.ndarray:
    """For the v2 linear decoder (a 1x1 conv to 640 channels at 1/8, laid out pixel-major
    ``(row, col, channel)`` over the 8x8 patch): the index, in a channel-major flattened patch
    (``PixelUnshuffle(8)`` order, the PCA's), of each of the 640 conv output channels."""
    q = np.arange(64 * N_MAP_CHANNELS)
    pix, ch = np.divmod(q, N_MAP_CHANNELS)
    return ch * 64 + pix


def inverse_activate(maps: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """Raw channels that :func:`activate` maps (approximately, within clamps) back to ``maps``:
    normal slopes (x/z, y/z), logits of k_d, of (alpha - 0.02)/0.98 and of k_s / (1 - k_d).
    Raw channel 2 is unused by :func:`activate` and set to 0."""
    n = maps[:, 0:3]
    nz = n[:, 2:3].clamp_min(0.05)
    pq = n[:, 0:2] / nz
    kd = maps[:, 3:6].clamp(eps, 1 - eps)
    a = (maps[:, 6:7] - ALPHA_MIN) / (ALPHA_MAX - ALPHA_MIN)
    ks = maps[:, 7:10] / (1 - maps[:, 3:6]).clamp_min(eps)
    return torch.cat([pq, torch.zeros_like(nz), torch.logit(kd), torch.logit(a.clamp(eps, 1 - eps)),
                      torch.logit(ks.clamp(eps, 1 - eps))], 1)


def reach_of(modules: nn.Module, cells_per_px: float = 1.0) -> float:
    """Receptive radius, in cells of its input, of a stack of stride-1 convolutions and pixel
    shuffles (``modules``, walked in order), whose input has ``cells_per_px`` of those cells per
    pixel."""
    reach = 0.0
    for m in modules.modules():
        if isinstance(m, nn.Conv2d):
            reach += (m.kernel_size[0] // 2) * cells_per_px
        elif isinstance(m, nn.PixelShuffle):
            cells_per_px /= m.upscale_factor
    return reach


class SVBRDFAutoencoder(nn.Module):
    """Fully convolutional SVBRDF auto-encoder with a spatial latent at 1/8 resolution.

    ``encode(maps (B, 10, H, W)) -> z (B, C, H/8, W/8)``, ``decode(z) -> maps (B, 10, H, W)``
    (channel order :data:`MAP_CHANNELS`); ``H``, ``W`` multiples of 8.

    Each side is a linear per-8x8-patch code plus a convolutional residual:

    * encoder ``z = L_E(unshuffle8(inverse_activate(maps))) + N_E(normalize_input(maps))``:
      ``L_E`` a 1x1 conv over the 640 values of each patch; ``N_E`` a 4x4 space-to-depth
      (160 channels at 1/4) -> 1x1 conv -> residual blocks -> strided conv to 1/8 -> residual
      blocks -> 1x1 conv;
    * decoder ``maps = activate(shuffle8(L_D(z)) + N_D(z))``: ``L_D`` a 1x1 conv to 640 values
      per patch; ``N_D`` 3x3 conv -> residual blocks at 1/8 -> (1x1 conv + 2x depth-to-space +
      residual blocks) to 1/4 and 1/2 -> 3x3 conv to 40 channels -> 2x depth-to-space.

    Training initialises ``L_E``/``L_D`` with a PCA of raw-space patches and the last layers of
    ``N_E``/``N_D`` with zeros (:meth:`init_linear_from_pca`), so it starts as that PCA code and
    the convolutional parts learn what a linear patch code cannot.
    """

    def __init__(self, config: AEConfig | None = None):
        super().__init__()
        self.config = config = config or AEConfig()
        (w2, w4, w8), b, c = config.widths, config.blocks, config.latent_channels
        n = N_MAP_CHANNELS
        self.enc = nn.Sequential(
            nn.PixelUnshuffle(4), nn.Conv2d(16 * n, w4, 1), _level(w4, b),
            nn.SiLU(), nn.Conv2d(w4, w8, 4, stride=2, padding=1), _level(w8, b),
            nn.SiLU(), nn.Conv2d(w8, c, 1))
        self.enc_lin = nn.Sequential(nn.PixelUnshuffle(8), nn.Conv2d(64 * n, c, 1))
        if config.arch == "v1":
            self.dec = nn.Sequential(
                nn.Conv2d(c, w8, 3, padding=1), _level(w8, config.blocks8),
                *_up(w8, w4, b), *_up(w4, w2, b),
                nn.SiLU(), nn.Conv2d(w2, 4 * n, config.out_kernel, padding=config.out_kernel // 2),
                nn.PixelShuffle(2))
            self.dec_lin = nn.Sequential(nn.Conv2d(c, 64 * n, 1), nn.PixelShuffle(8))
        else:
            # ends at 1/4 (or, with a 1/2 level, at 1/2) with sub² * n channels laid out
            # (i, j, channel) for the sub x sub sub-pixels of each cell
            sub, k = config.sub_pixels, config.out_kernel
            self.dec = nn.Sequential(
                nn.Conv2d(c, w8, 3, padding=1), _level(w8, config.blocks8),
                *_up(w8, w4, b), *(_up(w4, w2, b) if w2 else []),
                nn.SiLU(), nn.Conv2d(w2 or w4, sub * sub * n, k, padding=k // 2))
            # per 1/8 cell its 8x8 patch, laid out (row, col, channel)
            self.dec_lin = nn.Sequential(nn.Conv2d(c, 64 * n, 1))
        self.to(memory_format=torch.channels_last)

    @torch.no_grad()
    def init_linear_from_pca(self, mean: torch.Tensor, basis: torch.Tensor):
        """Set the linear patch code to a PCA (``mean`` (640,), ``basis`` (C, 640) orthonormal
        rows, over :func:`inverse_activate` patches flattened channel-major) and zero the last
        layers of the convolutional residuals."""
        c = self.config.latent_channels
        if basis.shape != (c, 64 * N_MAP_CHANNELS) or mean.shape != (64 * N_MAP_CHANNELS,):
            raise ValueError(f"init_linear_from_pca: need mean (640,), basis ({c}, 640), got "
                             f"{tuple(mean.shape)}, {tuple(basis.shape)}")
        enc, dec = self.enc_lin[1], self.dec_lin[0]
        enc.weight.copy_(basis[:, :, None, None])
        enc.bias.copy_(-(basis @ mean))
        order = torch.from_numpy(_v2_patch_order()) if self.config.arch == "v2" else slice(None)
        dec.weight.copy_(basis.T[order][:, :, None, None])
        dec.bias.copy_(mean[order])
        last_dec = self.dec[-2] if self.config.arch == "v1" else self.dec[-1]
        for last in (self.enc[-1], last_dec):
            last.weight.zero_()
            last.bias.zero_()

    @staticmethod
    def _check(t: torch.Tensor, channels: int, what: str, mult: int):
        if t.ndim != 4 or t.shape[1] != channels:
            raise ValueError(f"{what}: expected a (B, {channels}, H, W) tensor, got {tuple(t.shape)}")
        if t.shape[2] % mult or t.shape[3] % mult:
            raise ValueError(f"{what}: H and W must be multiples of {mult}, got {tuple(t.shape[2:])}")

    def encode(self, maps: torch.Tensor) -> torch.Tensor:
        """maps (B, 10, H, W) -> z (B, C, H/8, W/8)."""
        self._check(maps, N_MAP_CHANNELS, "encode", 8)
        x = normalize_input(maps).contiguous(memory_format=torch.channels_last)
        u = inverse_activate(maps).contiguous(memory_format=torch.channels_last)
        return self.enc(x) + self.enc_lin(u)

    def _raw_parts(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """v2: the two addends of the raw maps, as views of channels-last storage with the 10
        raw channels innermost: the convolutional part ``(B, 8h/s, 8w/s, s, s, 10)`` (each cell
        of the last conv and its s x s sub-pixels, s = :attr:`AEConfig.sub_pixels`) and the
        linear patch code ``(B, h, w, 8, 8, 10)``."""
        self._check(z, self.config.latent_channels, "decode", 1)
        z = z.contiguous(memory_format=torch.channels_last)
        conv, lin = self.dec(z), self.dec_lin(z)          # (B, s²·10, 8h/s, 8w/s), (B, 640, h, w)
        B, _, h, w = lin.shape
        n, s = N_MAP_CHANNELS, self.config.sub_pixels
        return (conv.permute(0, 2, 3, 1).reshape(B, 8 * h // s, 8 * w // s, s, s, n),
                lin.permute(0, 2, 3, 1).reshape(B, h, w, 8, 8, n))

    def decode_raw(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, C, h, w) -> the 10 raw (pre-activation) channels at (8h, 8w)."""
        if self.config.arch == "v2":
            conv, lin = self._raw_parts(z)
            B, h, w = lin.shape[:3]
            n = N_MAP_CHANNELS
            return (conv.permute(0, 5, 1, 3, 2, 4).reshape(B, n, 8 * h, 8 * w)
                    + lin.permute(0, 5, 1, 3, 2, 4).reshape(B, n, 8 * h, 8 * w))
        self._check(z, self.config.latent_channels, "decode", 1)
        z = z.contiguous(memory_format=torch.channels_last)
        return self.dec(z) + self.dec_lin(z)

    def pixel_rows(self, index, width: int) -> tuple[torch.Tensor, ...]:
        """Gather indices for :meth:`decode_rows`: ``index`` are flat row-major indices
        ``y * width + x`` into the decoded (8h, 8w = width) image. Computed once per fit."""
        idx = torch.as_tensor(np.asarray(index), dtype=torch.int64)
        if self.config.arch == "v1":
            return (idx,)
        if width % 8:
            raise ValueError(f"pixel_rows: width must be a multiple of 8, got {width}")
        y, x = idx // width, idx % width
        s = self.config.sub_pixels
        return (((y // s) * (width // s) + x // s) * (s * s) + (y % s) * s + x % s,
                ((y // 8) * (width // 8) + x // 8) * 64 + (y % 8) * 8 + x % 8)

    def decode_rows(self, z: torch.Tensor, rows: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """Valid maps of some pixels only, as rows ``(P, 10)`` (:func:`activate_rows`), from a
        single latent ``z (1, C, h, w)``; ``rows`` from :meth:`pixel_rows`. Equals
        ``decode(z)[0]`` at those pixels; v2 never forms the full-resolution maps."""
        if z.shape[0] != 1:
            raise ValueError(f"decode_rows: one latent at a time, got a batch of {z.shape[0]}")
        n = N_MAP_CHANNELS
        if self.config.arch == "v2":
            conv, lin = self._raw_parts(z)
            raw = (conv.reshape(-1, n).index_select(0, rows[0])
                   + lin.reshape(-1, n).index_select(0, rows[1]))
        else:
            raw = self.decode_raw(z).permute(0, 2, 3, 1).reshape(-1, n).index_select(0, rows[0])
        return activate_rows(raw)

    def decoder_reach(self) -> float:
        """Receptive radius of the decoder in latent cells: an output pixel depends only on the
        cells of z within this distance of its own cell (so a crop of z with this margin decodes
        the pixels inside it exactly)."""
        return reach_of(self.dec)

    def decoder_stages(self) -> tuple:
        """The decoder as stages ``(fn, scale, margin)``, run one after another from z: ``fn`` maps
        its input ``(B, C, h, w)`` to ``(B, C', scale·h, scale·w)`` and decodes a region of its
        input exactly given ``margin`` more cells of it on every side (its reach, rounded up), so
        that :mod:`mi_svbrdf.prior.banded` can run each stage on the region the next one reads.
        v1: the 1/8 level, then the steps up to 1/4, 1/2 and full resolution, to whose raw maps
        :meth:`decoder_linear` is added; v2: :meth:`decode_raw` whole (the linear code included)."""
        if self.config.arch != "v1":
            return ((self.decode_raw, 8, math.ceil(self.decoder_reach())),)
        d = self.dec
        out = []
        for part in (d[:2], d[2:6], d[6:10], d[10:]):
            scale = 1
            for m in part.modules():
                if isinstance(m, nn.PixelShuffle):
                    scale *= m.upscale_factor
            out.append((part, scale, math.ceil(reach_of(part))))
        return tuple(out)

    def decoder_linear(self):
        """v1: the linear patch code ``(fn, 8)`` added to the last stage of :meth:`decoder_stages`
        (z to raw maps at 8x, each output pixel from its own cell only); v2: None."""
        return (self.dec_lin, 8) if self.config.arch == "v1" else None

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, C, h, w) -> valid maps (B, 10, 8h, 8w)."""
        return activate(self.decode_raw(z))

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(maps))


# --------------------------------------------------------------------------------------------
# numpy <-> tensor helpers
# --------------------------------------------------------------------------------------------

def maps_to_tensor(diffuse, specular, roughness, detail_normal) -> torch.Tensor:
    """Stack numpy maps into a float32 ``(1, 10, H, W)`` tensor (channel order MAP_CHANNELS).

    ``diffuse``, ``specular``, ``detail_normal``: (H, W, 3); ``roughness``: (H, W), (H, W, 1)
    or (H, W, 3) (replicated channels; the first is used).
    """
    r = np.asarray(roughness, np.float32)
    if r.ndim == 3:
        r = r[..., 0]
    parts = {"detail_normal": np.asarray(detail_normal, np.float32),
             "diffuse": np.asarray(diffuse, np.float32), "specular": np.asarray(specular, np.float32)}
    for k, a in parts.items():
        if a.ndim != 3 or a.shape[2] != 3 or a.shape[:2] != r.shape:
            raise ValueError(f"maps_to_tensor: {k} must be (H, W, 3) matching roughness {r.shape}, "
                             f"got {a.shape}")
    x = np.concatenate([parts["detail_normal"], parts["diffuse"], r[..., None], parts["specular"]], -1)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None]


def tensor_to_maps(t: torch.Tensor) -> dict[str, np.ndarray]:
    """The inverse of :func:`maps_to_tensor` for one item: ``(1, 10, H, W)`` or ``(10, H, W)`` ->
    dict with ``diffuse``, ``specular``, ``detail_normal`` (H, W, 3) and ``roughness`` (H, W)."""
    if t.ndim == 4:
        if t.shape[0] != 1:
            raise ValueError(f"tensor_to_maps: batch of {t.shape[0]}, expected 1")
        t = t[0]
    if t.ndim != 3 or t.shape[0] != N_MAP_CHANNELS:
        raise ValueError(f"tensor_to_maps: expected (10, H, W), got {tuple(t.shape)}")
    a = t.detach().to("cpu", torch.float32).numpy().transpose(1, 2, 0)
    return {"detail_normal": np.ascontiguousarray(a[..., 0:3]), "diffuse": np.ascontiguousarray(a[..., 3:6]),
            "roughness": np.ascontiguousarray(a[..., 6]), "specular": np.ascontiguousarray(a[..., 7:10])}


def material_to_tensor(m) -> torch.Tensor:
    """A :class:`mi_svbrdf.synth.materials.Material` as a ``(1, 10, H, W)`` tensor."""
    return maps_to_tensor(m.diffuse, m.specular, m.roughness, m.detail_normal)


# --------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------

def save_prior(model: SVBRDFAutoencoder, path, extra: dict | None = None) -> Path:
    """Save ``model`` (config + float32 weights + ``extra`` metadata) atomically to ``path``."""
    from mi_svbrdf.io.atomic import atomic_write
    cfg = asdict(model.config)
    cfg["widths"] = list(cfg["widths"])
    state = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in model.state_dict().items()}
    payload = {"format": "mi_svbrdf.prior/1", "config": cfg, "state_dict": state, "extra": extra or {}}
    return atomic_write(path, lambda tmp: torch.save(payload, tmp))


#: The ``format`` entry of a prior checkpoint (:func:`save_prior`).
PRIOR_FORMAT = "mi_svbrdf.prior/1"

#: What other mi_svbrdf checkpoints are, by their ``format``, for the message refusing them.
_OTHER_FORMATS = {"mi_svbrdf.init_net/1": "the learned initializer's weights (train-init), not a prior"}


def load_checkpoint(path=None, flag: str = "--prior") -> dict:
    """Read a prior checkpoint (no code is unpickled: ``weights_only=True``); refuse a file that
    is not one, or another kind of checkpoint (``format`` not :data:`PRIOR_FORMAT`), naming it
    and ``flag`` (the option that named the file)."""
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise FileNotFoundError(f"prior weights not found: {path}")
    try:
        import warnings
        with warnings.catch_warnings():         # a foreign file: our one line, not torch's warnings
            warnings.simplefilter("ignore")
            ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - report any unpickling failure with the file name
        raise ValueError(f"{path}: not a readable mi_svbrdf prior checkpoint (truncated or foreign: "
                         f"{type(e).__name__}); name another {flag} or retrain it") from None
    fmt = ck.get("format") if isinstance(ck, dict) else None
    if fmt is not None and fmt != PRIOR_FORMAT:
        what = _OTHER_FORMATS.get(fmt, f"a checkpoint of format {fmt!r}, not a prior")
        raise ValueError(f"{path}: is {what} (a prior checkpoint has format {PRIOR_FORMAT!r}); "
                         f"name another {flag}")
    for key in ("config", "state_dict"):
        if not isinstance(ck, dict) or key not in ck:
            raise ValueError(f"{path}: not a prior checkpoint (missing key {key!r}); name another {flag}")
    return ck


def load_prior(path=None, flag: str = "--prior") -> SVBRDFAutoencoder:
    """Load an auto-encoder (the shipped ``weights/prior.pt`` by default) on the CPU, in eval
    mode, with gradients of its parameters switched off. Needs no network. A file that is not a
    prior checkpoint is refused (``ValueError`` naming it and ``flag``)."""
    ck = load_checkpoint(path, flag=flag)
    try:
        config = AEConfig(**ck["config"])
    except TypeError as e:
        raise ValueError(f"{path or DEFAULT_WEIGHTS}: its config is not a prior's ({e}); "
                         f"name another {flag}") from None
    model = SVBRDFAutoencoder(config)
    try:
        model.load_state_dict(ck["state_dict"])
    except RuntimeError as e:
        raise ValueError(f"{path or DEFAULT_WEIGHTS}: weights do not match the config ({e})") from e
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    model.extra = ck.get("extra", {})
    return model
