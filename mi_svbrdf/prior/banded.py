"""Banded decoding: the decoder run on horizontal bands of z, side by side, with a fixed split.

With more than one torch thread, oneDNN picks its summation order by the thread count, so the
decoder's gradients (and, for some shapes, its outputs) would differ between 1 and 2 threads
(docs/performance.md). Here every band is decoded and back-propagated by a single torch thread,
and the split into bands depends only on the height of z, never on how many bands run at once:
the same z gives the same bytes with one worker or several.

Each band carries the decoder's reach (:func:`~mi_svbrdf.prior.autoencoder.reach_of`, rounded up)
of extra latent rows on each side, so that its inner rows decode as from the whole z; a band's
output is its inner rows only, and the gradients of the rows that two bands share are added band
by band, in order. The margins cost extra work, so the v1 decoder runs in two stages
(:meth:`SVBRDFAutoencoder.decoder_stages`): its 1/8 level on bands of z with that level's own
reach (3 cells), then the rest on the same bands of the level's output with the rest's (2 cells),
instead of 5 cells of margin for the whole; the linear patch code needs none. A z too short for
two bands of useful height is decoded whole, as :meth:`SVBRDFAutoencoder.decode_rows` does, bit
for bit.
"""
from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from .autoencoder import N_MAP_CHANNELS, activate_rows, reach_of

#: A band's inner rows must be at least this many times its margin (in latent rows) for a z to be
#: split; below it the margins' extra work outweighs the second core.
MIN_INNER_PER_MARGIN = 2


def band_rows(h: int, margin: int, bands: int) -> list:
    """``(r0, r1, o0, o1)`` per band of a z with ``h`` rows: the band decodes z rows ``[r0, r1)``
    (its inner rows ``[o0, o1)`` plus up to ``margin`` on each side, clipped to z) and keeps the
    output of its inner rows. The inner rows tile ``[0, h)`` in order, as evenly as they can."""
    if bands < 1 or h < bands:
        raise ValueError(f"band_rows: need 1 <= bands <= h, got bands={bands}, h={h}")
    edges = [round(i * h / bands) for i in range(bands + 1)]
    return [(max(o0 - margin, 0), min(o1 + margin, h), o0, o1) for o0, o1 in zip(edges, edges[1:])]


def plan_bands(h: int, margin: int, max_bands: int = 2) -> int:
    """The number of bands for a z of ``h`` rows: as many as ``max_bands`` whose inner rows are
    each at least :data:`MIN_INNER_PER_MARGIN` · ``margin``, and at least 1."""
    if max_bands < 1:
        raise ValueError(f"plan_bands: max_bands must be >= 1, got {max_bands}")
    need = max(MIN_INNER_PER_MARGIN * margin, 1)
    return max(1, min(max_bands, h // need))


class BandedDecoder:
    """The decoded maps of some pixels of ``model`` (frozen, no weight needing a gradient, when
    z is split), for latents of ``shape`` ``(h, w)``, differentiable in z: :meth:`decode_rows` equals
    ``model.decode_rows(z, model.pixel_rows(index, 8 w))`` up to rounding (exactly, when z is
    not split). z is split across its longer side into at most ``max_bands`` bands
    (:func:`plan_bands`, on the whole decoder's reach), of which ``workers`` run at once; the
    result does not depend on ``workers``."""

    def __init__(self, model, shape, index, max_bands: int = 2, workers: int = 1):
        if workers < 1:
            raise ValueError(f"BandedDecoder: workers must be >= 1, got {workers}")
        h, w = int(shape[0]), int(shape[1])
        self.model = model
        self.margin = math.ceil(model.decoder_reach())
        self.dim = 2 if h >= w else 3                    # split the longer side
        n = h if self.dim == 2 else w
        self.bands = plan_bands(n, self.margin, max_bands)
        if self.bands > 1 and any(p.requires_grad for p in model.parameters()):
            raise ValueError("BandedDecoder: with bands the model's weights must be frozen (requires_grad False)")
        self.workers = min(int(workers), self.bands)
        stages = model.decoder_stages()
        if len(stages) == 2:           # v1: the 1/8 level, the rest on its output; the linear code from z
            self.stages = [(f, math.ceil(reach_of(f))) for f in stages]
            self.linear = model.dec_lin
        else:
            self.stages, self.linear = [(model.decode_raw, self.margin)], None
        self.plans = [band_rows(n, m, self.bands) for _, m in self.stages]
        self.linear_plan = band_rows(n, 0, self.bands)         # the inner rows alone: no reach
        if self.bands == 1:
            self.index = model.pixel_rows(index, 8 * w)
        else:
            self.index = torch.as_tensor(np.asarray(index), dtype=torch.int64)
        self._pool = None

    def decode_rows(self, z):
        """Valid maps ``(P, 10)`` of the pixels ``index`` (:func:`activate_rows`)."""
        if self.bands == 1:
            return self.model.decode_rows(z, self.index)
        raw = _Banded.apply(z, self)
        return activate_rows(raw.permute(0, 2, 3, 1).reshape(-1, N_MAP_CHANNELS).index_select(0, self.index))

    def _map(self, fn, items):
        """``fn`` of every item, in order, each on one torch thread; the caller's torch thread
        count is back afterwards."""
        before = torch.get_num_threads()
        try:
            if self.workers == 1:
                _one_thread()
                return [fn(x) for x in items]
            if self._pool is None:        # kept: a new thread's first convolutions are slow
                self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="mi_svbrdf-band")
            return list(self._pool.map(lambda x: (_one_thread(), fn(x))[1], items))
        finally:
            if torch.get_num_threads() != before:
                torch.set_num_threads(before)

    def _forward(self, f, x, plan) -> tuple:
        """``f`` on the bands ``plan`` of ``x`` (detached): the inner outputs side by side, and per
        band its input leaf and inner output (their graph, for :meth:`_backward`)."""
        dim = self.dim

        def run(band):
            r0, r1, o0, o1 = band
            with torch.enable_grad():
                xb = x.narrow(dim, r0, r1 - r0).clone().requires_grad_(True)
                y = f(xb)
                s = y.shape[dim] // (r1 - r0)                  # output pixels per input cell
                return xb, y.narrow(dim, s * (o0 - r0), s * (o1 - o0))
        parts = self._map(run, plan)
        return torch.cat([out.detach() for _, out in parts], dim), parts

    def _backward(self, parts, plan, grad, shape):
        """The gradient of :meth:`_forward`'s input (of ``shape``) from that of its output."""
        dim = self.dim
        edges = [0]
        for _, out in parts:
            edges.append(edges[-1] + out.shape[dim])

        def run(i):
            xb, out = parts[i]
            g = grad.narrow(dim, edges[i], edges[i + 1] - edges[i]).contiguous(memory_format=torch.channels_last)
            torch.autograd.backward(out, g)
            return xb.grad
        grads = self._map(run, range(len(parts)))
        gx = torch.zeros(shape, dtype=grads[0].dtype)
        for (r0, r1, _, _), g in zip(plan, grads):             # in band order: a fixed sum
            gx.narrow(dim, r0, r1 - r0).add_(g)
        return gx

    def close(self):
        """Stop the worker threads (a later call starts them again)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _one_thread():
    """One torch intra-op thread for this thread's convolutions. OpenMP keeps the count per
    thread, so a new worker does not inherit the caller's; torch's own count is process-wide, and
    :meth:`BandedDecoder._map` restores it."""
    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)


class _Banded(torch.autograd.Function):
    """z -> the raw maps of :class:`BandedDecoder`: its stages one after the other, each on bands,
    plus the linear patch code; each band's graph is kept for the backward."""

    @staticmethod
    def forward(ctx, z, dec: BandedDecoder):
        x, saved = z.detach(), []
        for (f, _), plan in zip(dec.stages, dec.plans):
            y, parts = dec._forward(f, x, plan)
            saved.append((parts, plan, x.shape))
            x = y
        lin = None
        if dec.linear is not None:
            lin, parts = dec._forward(dec.linear, z.detach(), dec.linear_plan)
            ctx.linear = (parts, dec.linear_plan, z.shape)
        ctx.saved, ctx.dec = saved, dec
        return x if lin is None else x + lin

    @staticmethod
    def backward(ctx, grad):
        dec, g = ctx.dec, grad
        for parts, plan, shape in reversed(ctx.saved):
            g = dec._backward(parts, plan, g, shape)
        if dec.linear is not None:
            g = g + dec._backward(*ctx.linear[:2], grad, ctx.linear[2])
        ctx.saved = ctx.linear = None
        return g, None
