"""Banded decoding: the decoder run on the object's region of z only, in bands side by side.

The latent stage needs the decoded maps of the object's pixels alone. Here the decoder runs
stage by stage (:meth:`SVBRDFAutoencoder.decoder_stages`: v1 its 1/8 level, then each step up
to 1/4, 1/2 and full resolution; v2 in one stage), and each stage computes only the region
that the next one reads: the object's bounding box in cells, grown at every stage by the reach
of the stages after it (:func:`~mi_svbrdf.prior.autoencoder.reach_of`, rounded up in that
stage's own pixels). The linear patch code needs no margin. A pixel of the box decodes exactly
as from the whole z (the cells a crop leaves out cannot reach it), with far less area than the
whole maps at the fine levels, where most of the work is.

With more than one torch thread, oneDNN picks its summation order by the thread count, so the
decoder's gradients (and, for some shapes, its outputs) would differ between 1 and 2 threads
(docs/performance.md). So every stage's region is cut into bands across the box's longer side,
each band decoded and back-propagated by a single torch thread, and the cut depends only on the
box, never on how many bands run at once: the same z gives the same bytes with one worker or
several. A band carries its stage's reach of extra rows on each side, so that its inner rows
decode as from the whole region; the gradients of the rows that two bands share are added band
by band, in order.
"""
from __future__ import annotations

import math
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from .autoencoder import N_MAP_CHANNELS, activate_rows

#: A band's inner rows must be at least this many times the decoder's reach (in latent rows) for
#: the box to be split; below it the margins' extra work outweighs the second core.
MIN_INNER_PER_MARGIN = 2


def plan_bands(h: int, margin: int, max_bands: int = 2) -> int:
    """The number of bands for a box of ``h`` latent rows: as many as ``max_bands`` whose inner
    rows are each at least :data:`MIN_INNER_PER_MARGIN` · ``margin``, and at least 1."""
    if max_bands < 1:
        raise ValueError(f"plan_bands: max_bands must be >= 1, got {max_bands}")
    need = max(MIN_INNER_PER_MARGIN * margin, 1)
    return max(1, min(max_bands, h // need))


def axis_plan(n: int, lo: int, hi: int, stages, bands: int) -> tuple:
    """Along one axis of a z with ``n`` cells, for the output cells ``[lo, hi)``: per stage
    ``(scale, margin)`` of ``stages``, the reads of its bands, ``(w0, w1, k0, k1)`` each: input
    ``[w0, w1)`` relative to the origin of the stage's input tensor, and output ``[k0, k1)``
    kept, relative to the band's own output. Also the final narrowing ``(start, length)`` of the
    last stage's output to the pixels of ``[lo, hi)``. Every stage's bands tile the region it
    outputs, so the next stage reads from their concatenation."""
    if not 0 <= lo < hi <= n:
        raise ValueError(f"axis_plan: need 0 <= lo < hi <= n, got {lo}, {hi}, {n}")
    ext = [n]
    for s, _ in stages:
        ext.append(ext[-1] * s)
    tiles, need = [], (ext[-1] * lo // ext[0], ext[-1] * hi // ext[0])
    for k in range(len(stages) - 1, -1, -1):          # backwards: what each stage must output
        s, m = stages[k]
        t0, t1 = need[0] // s, -(-need[1] // s)
        tiles.append((t0, t1))
        need = (max(t0 - m, 0), min(t1 + m, ext[k]))
    tiles.reverse()
    plans, origin = [], 0                              # origin: of the stage's input tensor
    for (s, m), (t0, t1), e in zip(stages, tiles, ext):
        edges = [t0 + round(i * (t1 - t0) / bands) for i in range(bands + 1)]
        plan = []
        for o0, o1 in zip(edges, edges[1:]):
            w0, w1 = max(o0 - m, 0), min(o1 + m, e)
            plan.append((w0 - origin, w1 - origin, s * (o0 - w0), s * (o1 - w0)))
        plans.append(plan)
        origin = s * t0
    first = ext[-1] * lo // ext[0]
    return plans, (first - origin, ext[-1] * (hi - lo) // ext[0])


class BandedDecoder:
    """The decoded maps of some pixels of ``model`` (frozen: no weight needing a gradient), for
    latents of ``shape`` ``(h, w)``, differentiable in z: :meth:`decode_rows` equals
    ``model.decode_rows(z, model.pixel_rows(index, 8 w))`` up to rounding. Only the region of
    the pixels' bounding box is decoded, stage by stage (module docstring), and split across the
    box's longer side into at most ``max_bands`` bands (:func:`plan_bands`, on the whole
    decoder's reach), of which ``workers`` run at once; the result does not depend on
    ``workers``. A model whose weights need gradients (training), and a one-stage decoder (v2)
    in one band, are decoded by the model's own
    :meth:`~mi_svbrdf.prior.autoencoder.SVBRDFAutoencoder.decode_rows`."""

    def __init__(self, model, shape, index, max_bands: int = 2, workers: int = 1):
        if workers < 1:
            raise ValueError(f"BandedDecoder: workers must be >= 1, got {workers}")
        if max_bands < 1:
            raise ValueError(f"BandedDecoder: max_bands must be >= 1, got {max_bands}")
        h, w = int(shape[0]), int(shape[1])
        idx = torch.as_tensor(np.asarray(index), dtype=torch.int64)
        if idx.numel() == 0 or int(idx.min()) < 0 or int(idx.max()) >= 64 * h * w:
            raise ValueError(f"BandedDecoder: index must be non-empty flat pixel indices into the "
                             f"{8 * h} x {8 * w} maps")
        self.model = model
        self.margin = math.ceil(model.decoder_reach())
        ys, xs = idx // (8 * w), idx % (8 * w)
        box = (int(ys.min()) // 8, int(ys.max()) // 8 + 1, int(xs.min()) // 8, int(xs.max()) // 8 + 1)
        self.box = box
        self.dim = 2 if box[1] - box[0] >= box[3] - box[2] else 3       # split the box's longer side
        long_side = box[1] - box[0] if self.dim == 2 else box[3] - box[2]
        self.bands = plan_bands(long_side, self.margin, max_bands)
        stages = model.decoder_stages()
        # the model's own path: for trainable weights (the bands' backward gives z's gradient
        # only), and for a one-stage decoder in one band (v2's decode_rows never forms the full
        # maps, which is faster than its box: 46.2 against 50.5 ms per latent iteration at 256²)
        self.whole = any(p.requires_grad for p in model.parameters()) or (self.bands == 1 and len(stages) == 1)
        if self.whole:
            self.bands, self.workers = 1, 1
            self.index = model.pixel_rows(idx, 8 * w)
            self._pool = None
            return
        self.workers = min(int(workers), self.bands)
        self.fns = [f for f, _, _ in stages]
        sm = [(s, m) for _, s, m in stages]
        rows, self.row_cut = axis_plan(h, box[0], box[1], sm, self.bands if self.dim == 2 else 1)
        cols, self.col_cut = axis_plan(w, box[2], box[3], sm, self.bands if self.dim == 3 else 1)
        self.plans = [_cross(r, c, self.dim) for r, c in zip(rows, cols)]
        lin = model.decoder_linear()
        self.linear = None
        if lin is not None:
            lr, _ = axis_plan(h, box[0], box[1], [(lin[1], 0)], self.bands if self.dim == 2 else 1)
            lc, _ = axis_plan(w, box[2], box[3], [(lin[1], 0)], self.bands if self.dim == 3 else 1)
            self.linear = (lin[0], _cross(lr[0], lc[0], self.dim))
        width = 8 * (box[3] - box[2])
        self.index = (ys - 8 * box[0]) * width + (xs - 8 * box[2])
        self._pool = None

    def decode_rows(self, z):
        """Valid maps ``(P, 10)`` of the pixels ``index`` (:func:`activate_rows`)."""
        if self.whole:
            return self.model.decode_rows(z, self.index)
        if z.shape[0] != 1:
            raise ValueError(f"BandedDecoder.decode_rows: one latent at a time, got a batch of {z.shape[0]}")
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
        """``f`` on the bands ``plan`` of ``x`` (detached): their kept outputs joined along the
        split side, and per band its input leaf, its whole output and the kept part's slices
        (the graph, for :meth:`_backward`)."""
        def run(band):
            (r0, r1, a0, a1), (c0, c1, b0, b1) = band
            with torch.enable_grad():
                xb = x[:, :, r0:r1, c0:c1].clone(memory_format=torch.channels_last).requires_grad_(True)
                return xb, f(xb), (slice(None), slice(None), slice(a0, a1), slice(b0, b1))
        parts = self._map(run, plan)
        outs = [y.detach()[keep] for _, y, keep in parts]
        return (outs[0] if len(outs) == 1 else torch.cat(outs, self.dim)), parts

    def _backward(self, parts, plan, grad, shape):
        """The gradient of :meth:`_forward`'s input (of ``shape``) from that of its output."""
        dim = self.dim
        edges = [0]
        for *_, keep in parts:
            k = keep[dim]
            edges.append(edges[-1] + k.stop - k.start)

        def run(i):
            xb, y, keep = parts[i]
            # the whole output's gradient, channels-last as the convolutions run (a gradient
            # through a slice of y would arrive in the default layout and cost a reorder)
            gy = torch.zeros_like(y, memory_format=torch.channels_last)
            gy[keep] = grad.narrow(dim, edges[i], edges[i + 1] - edges[i])
            torch.autograd.backward(y, gy)
            return xb.grad
        grads = self._map(run, range(len(parts)))
        if len(grads) == 1 and tuple(grads[0].shape) == tuple(shape):
            return grads[0]                                   # one band that read all of its input
        gx = torch.zeros(shape, dtype=grads[0].dtype).contiguous(memory_format=torch.channels_last)
        for ((r0, r1, _, _), (c0, c1, _, _)), g in zip(plan, grads):     # in band order: a fixed sum
            gx[:, :, r0:r1, c0:c1].add_(g)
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


def _cross(rows: list, cols: list, dim: int) -> list:
    """Per band its ``(row read, col read)``: the split side's bands, each with the one read of
    the other side."""
    return [(r, cols[0]) for r in rows] if dim == 2 else [(rows[0], c) for c in cols]


_THREAD = threading.local()


def _one_thread():
    """One torch intra-op thread for this thread's convolutions. torch's count is process-wide,
    but OpenMP keeps its own per thread, and a new thread starts from OpenMP's default (all
    cores), so every thread sets it once itself, whatever torch reports; the caller's count is
    restored by :meth:`BandedDecoder._map`."""
    if not getattr(_THREAD, "one", False) or torch.get_num_threads() != 1:
        torch.set_num_threads(1)
        _THREAD.one = True


class _Banded(torch.autograd.Function):
    """z -> the raw maps of the box of :class:`BandedDecoder`: its stages one after the other,
    each on bands of the region the next reads, plus the linear patch code; each band's graph is
    kept for the backward."""

    @staticmethod
    def forward(ctx, z, dec: BandedDecoder):
        x, saved = z.detach().contiguous(memory_format=torch.channels_last), []
        for f, plan in zip(dec.fns, dec.plans):
            y, parts = dec._forward(f, x, plan)
            saved.append((parts, plan, x.shape))
            x = y
        (rs, rn), (cs, cn) = dec.row_cut, dec.col_cut
        ctx.last_shape = x.shape                          # the last stage's joined output
        x = x[:, :, rs:rs + rn, cs:cs + cn]
        if dec.linear is not None:
            f, plan = dec.linear
            lin, parts = dec._forward(f, z.detach().contiguous(memory_format=torch.channels_last), plan)
            ctx.linear = (parts, plan, z.shape)
            x = x + lin
        ctx.saved, ctx.dec = saved, dec
        ctx.out_shape = (rs, rn, cs, cn)
        return x

    @staticmethod
    def backward(ctx, grad):
        dec = ctx.dec
        rs, rn, cs, cn = ctx.out_shape
        g = torch.zeros(ctx.last_shape, dtype=grad.dtype).contiguous(memory_format=torch.channels_last)
        g[:, :, rs:rs + rn, cs:cs + cn] = grad
        for parts, plan, in_shape in reversed(ctx.saved):
            g = dec._backward(parts, plan, g, in_shape)
        if dec.linear is not None:
            g = g + dec._backward(*ctx.linear[:2], grad, ctx.linear[2])
        ctx.saved = ctx.linear = None
        return g, None
