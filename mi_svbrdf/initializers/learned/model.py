"""The learned single-image initializer's network: collocated photo + mask → n_b, depth, SVBRDF.

A compact U-Net (``channels_last``): ``levels`` resolutions, two 3×3 conv–BN–ReLU per level,
stride-2 convolutions down, bilinear ×2 up with skip concatenations, and a 1×1 head. Its stride
is ``2 ** (levels − 1)`` (16 by default): any image whose sides are multiples of it works
(128², 256², ...).

Input, ``(N, 6, H, W)`` (:func:`prepare_input`):

=========  ==================================================================================
channels   content
=========  ==================================================================================
0-2        ``log(x + 0.02)`` of the linear image ``x`` divided by its mean over the mask (so
           the exposure does not matter); ``log 0.02`` outside the mask
3          the mask (0/1)
4-5        the camera-frame slopes ``(x/z, y/z)`` of every pixel's ray (they carry the fov)
=========  ==================================================================================

Output (:meth:`InitNet.forward`), every quantity valid by construction:

============  ========  ===========================================================================
key           shape     meaning
============  ========  ===========================================================================
``normal``    (N,3,H,W) unit base normal in the camera frame (right, up, towards the camera),
                        built in each pixel's view frame with a positive component along the
                        view direction ``v``: it always faces the camera (``n·v ≥ 0.05/|n'|``)
``depth``     (N,1,H,W) depth along the view axis over the camera distance, in (0.1, 1.9)
``diffuse``   (N,3,H,W) k_d in (0, 1)
``roughness`` (N,1,H,W) GGX α in (0.02, 1)
``specular``  (N,3,H,W) k_s in (0, 1)
============  ========  ===========================================================================

k_d and k_s are predicted up to the unknown exposure (the network learns the materials' typical
level); :mod:`mi_svbrdf.initializers.learned.initializer` calibrates their scale against I_col when the flash
intensity is known.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

IN_CHANNELS = 6
OUT_CHANNELS = 11
LOG_EPS = 0.02
"""The ε of the input's ``log(x + ε)``."""
#: Shipped weights (loaded with no network access).
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "init_net.pt"


@dataclass
class InitNetConfig:
    """Architecture of :class:`InitNet`."""

    widths: tuple = (16, 32, 64, 96, 128)
    """Channels per level, finest first; the number of entries is the number of levels."""
    min_normal_z: float = 0.05
    """Floor of the (pre-normalisation) normal component along the view direction."""

    def __post_init__(self):
        self.widths = tuple(int(w) for w in self.widths)
        if len(self.widths) < 2 or min(self.widths) < 1:
            raise ValueError(f"InitNetConfig.widths needs >= 2 positive entries, got {self.widths}")
        if not self.min_normal_z > 0:
            raise ValueError(f"InitNetConfig.min_normal_z must be > 0, got {self.min_normal_z}")

    @property
    def stride(self) -> int:
        return 2 ** (len(self.widths) - 1)


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True))


def view_frame(rays: torch.Tensor) -> tuple:
    """Per-pixel view frame ``(t1, t2, v)`` in camera coordinates from ray slopes ``(N,2,H,W)``.

    ``v`` points from the surface towards the camera (``(−x, −y, 1)`` normalised); ``t1`` is the
    camera's right axis made orthogonal to ``v``, ``t2 = v × t1``. Each is ``(N, 3, H, W)``.
    """
    x, y = rays[:, :1], rays[:, 1:2]
    one = torch.ones_like(x)
    v = torch.cat([-x, -y, one], 1)
    v = v / v.norm(dim=1, keepdim=True)
    ex = torch.cat([one, torch.zeros_like(x), torch.zeros_like(x)], 1)
    t1 = ex - (ex * v).sum(1, keepdim=True) * v
    t1 = t1 / t1.norm(dim=1, keepdim=True)
    t2 = torch.cross(v, t1, dim=1)
    return t1, t2, v


class InitNet(nn.Module):
    """The U-Net of the learned initializer (see the module docstring for inputs/outputs)."""

    def __init__(self, config: InitNetConfig | None = None):
        super().__init__()
        self.config = config or InitNetConfig()
        w = self.config.widths
        self.enc = nn.ModuleList([_block(IN_CHANNELS, w[0])] +
                                 [_block(w[i - 1], w[i], stride=2) for i in range(1, len(w))])
        self.dec = nn.ModuleList([_block(w[i + 1] + w[i], w[i]) for i in range(len(w) - 1)])
        self.head = nn.Conv2d(w[0], OUT_CHANNELS, 1)

    @property
    def stride(self) -> int:
        return self.config.stride

    def forward(self, x: torch.Tensor) -> dict:
        """``x`` (N, 6, H, W) → dict of outputs (N, C, H, W); H and W multiples of the stride."""
        if x.ndim != 4 or x.shape[1] != IN_CHANNELS:
            raise ValueError(f"InitNet input must be (N, {IN_CHANNELS}, H, W), "
                             f"got {tuple(x.shape)}")
        s = self.stride
        if x.shape[2] % s or x.shape[3] % s:
            raise ValueError(f"InitNet input size {x.shape[3]}x{x.shape[2]} is not a multiple of "
                             f"its stride {s}")
        rays = x[:, 4:6]
        skips = []
        h = x
        for enc in self.enc:
            h = enc(h)
            skips.append(h)
        for i in reversed(range(len(self.dec))):
            h = F.interpolate(h, size=skips[i].shape[2:], mode="bilinear", align_corners=False)
            h = self.dec[i](torch.cat([h, skips[i]], 1))
        o = self.head(h)
        return decode_outputs(o, rays, self.config.min_normal_z)


def decode_outputs(o: torch.Tensor, rays: torch.Tensor, min_normal_z: float = 0.05) -> dict:
    """Raw head outputs ``(N, 11, H, W)`` → the valid quantities (see the module docstring)."""
    t1, t2, v = view_frame(rays)
    nz = F.softplus(o[:, 2:3]) + min_normal_z
    n = o[:, 0:1] * t1 + o[:, 1:2] * t2 + nz * v
    n = n / n.norm(dim=1, keepdim=True)
    return {"normal": n,
            "depth": 1.0 + 0.9 * torch.tanh(o[:, 3:4]),
            "diffuse": torch.sigmoid(o[:, 4:7]),
            "roughness": 0.02 + 0.98 * torch.sigmoid(o[:, 7:8]),
            "specular": torch.sigmoid(o[:, 8:11])}


# ----------------------------------------------------------------------------------- input
def ray_slopes(fov_deg: float, width: int, height: int) -> np.ndarray:
    """``(2, H, W)`` camera-frame slopes (right, up) of the pixel-centre rays of a camera with a
    horizontal fov (the :class:`~mi_svbrdf.render.Camera` convention)."""
    t = np.tan(np.radians(float(fov_deg)) / 2)
    x = (2 * (np.arange(width) + 0.5) / width - 1) * t
    y = (1 - 2 * (np.arange(height) + 0.5) / height) * t * height / width
    return np.stack([np.broadcast_to(x[None, :], (height, width)),
                     np.broadcast_to(y[:, None], (height, width))]).astype(np.float32)


def normalise_image(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``(3, H, W)`` input channels 0-2 from a linear ``(H, W, 3)`` image and its bool mask."""
    img = np.asarray(image, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    mean = float(img[m].mean()) if m.any() else 0.0
    x = img / max(mean, 1e-8)
    x = np.where(m[..., None], np.log(np.maximum(x, 0) + LOG_EPS), np.log(LOG_EPS))
    return x.transpose(2, 0, 1).astype(np.float32)


def prepare_input(image: np.ndarray, mask: np.ndarray, fov_deg: float) -> np.ndarray:
    """The network input ``(6, H, W)`` float32 of one linear image ``(H, W, 3)``."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"image must be (H, W, 3), got {image.shape}")
    h, w = image.shape[:2]
    m = np.asarray(mask, dtype=bool)
    if m.shape != (h, w):
        raise ValueError(f"mask is {m.shape[1]}x{m.shape[0]} but the image is {w}x{h}")
    return np.concatenate([normalise_image(image, m), m[None].astype(np.float32),
                           ray_slopes(fov_deg, w, h)], 0)


# ----------------------------------------------------------------------------------- weights
def save_weights(model: InitNet, path, extra: dict | None = None, half: bool = True) -> Path:
    """Write a checkpoint (state dict in float16 with ``half``, config, extra info) atomically."""
    from mi_svbrdf.io.atomic import atomic_write
    path = Path(path)
    sd = {k: (v.half() if half and v.is_floating_point() else v).cpu()
          for k, v in model.state_dict().items()}
    ck = {"format": "mi_svbrdf.init_net/1", "config": asdict(model.config), "state_dict": sd,
          "extra": extra or {}}
    return atomic_write(path, lambda tmp: torch.save(ck, tmp))


def load_checkpoint(path=None) -> dict:
    """Read a checkpoint (default: the shipped weights) with no network access."""
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise FileNotFoundError(f"{path}: learned-initializer weights not found (train them with "
                                f"`mi-svbrdf train-init`)")
    ck = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ck, dict) or ck.get("format") != "mi_svbrdf.init_net/1":
        raise ValueError(f"{path}: not an init-net checkpoint")
    return ck


def load_model(path=None) -> InitNet:
    """The network of a checkpoint (default: the shipped weights), float32, eval mode."""
    ck = load_checkpoint(path)
    model = InitNet(InitNetConfig(**ck["config"]))
    model.load_state_dict({k: v.float() if v.is_floating_point() else v
                           for k, v in ck["state_dict"].items()})
    return model.eval().to(memory_format=torch.channels_last)
