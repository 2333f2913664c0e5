"""``python -m mi_svbrdf.cli.init_eval``: Init-row figures (diff, rou, spe, nrm) of the initializers on
benchmark objects, or the real-photo contact sheet (:mod:`mi_svbrdf.initializers.learned.evaluate`)."""
from __future__ import annotations

from pathlib import Path

from ..initializers.learned.evaluate import evaluate, real_sheet
from ..io.atomic import json_text
from .common import set_variant


def parse_indices(s: str) -> list:
    """``"0-3,7"`` → ``[0, 1, 2, 3, 7]``."""
    out = []
    for part in s.split(","):
        if "-" in part:
            a, b = part.split("-")
            out += list(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    return out


def main(argv=None) -> int:
    """Parse the flags, set the variant, print the Init rows (JSON means on the last line)."""
    import argparse
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--res", type=int, default=128)
    p.add_argument("--objects", default="0-20", help="benchmark indices, e.g. 0-20 or 0,3,15-20")
    p.add_argument("--init", default="learned,image", help="comma-separated initializers")
    p.add_argument("--weights", default=None, help="learned-initializer checkpoint")
    p.add_argument("--work-res", type=int, default=None, help="learned: working resolution")
    p.add_argument("--out", default=None, help="also write the JSON here")
    p.add_argument("--real-sheet", default=None, help="write the real-photo contact sheet here "
                                                      "and skip the benchmark")
    p.add_argument("--variant", default="llvm_ad_rgb")
    a = p.parse_args(argv)
    set_variant(a.variant)
    import mi_svbrdf.initializers  # noqa: F401  (registers "learned")
    from mi_svbrdf.initializers.learned.initializer import LearnedInitConfig
    lc = LearnedInitConfig(weights=a.weights)
    if a.work_res is not None:
        lc.work_res = a.work_res
    if a.real_sheet:
        print(f"wrote {real_sheet(a.real_sheet, config=lc)}")
        return 0
    res = evaluate(parse_indices(a.objects), a.res, tuple(a.init.split(",")), {"learned": lc})
    for k, m in res["mean"].items():
        print(f"mean {k:8s} diff {m['diff']:.4f} rou {m['rou']:.4f} spe {m['spe']:.4f} "
              f"nrm {m['nrm']:.2f}  ({m['seconds']:.2f} s/object)")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        from ..io.atomic import write_json
        write_json(a.out, res)
    print(json_text(res["mean"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
