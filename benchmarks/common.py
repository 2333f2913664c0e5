"""Helpers shared by the benchmark scripts: machine description, peak RSS, BENCHMARKS.md."""
from __future__ import annotations

import datetime
import os
import platform
import re
import resource
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def setup(threads: int = 2, torch_threads: bool = True):
    """What every benchmark does first: ``llvm_ad_rgb``, ``threads`` Dr.Jit (and torch) threads,
    the plugins registered."""
    import drjit as dr
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    dr.set_thread_count(threads)
    if torch_threads:
        import torch
        torch.set_num_threads(threads)
    import mi_svbrdf
    mi_svbrdf.register()


def machine() -> str:
    model = platform.processor() or "cpu"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores, {platform.system()} {platform.release()}"


def load_average() -> str:
    try:
        return " ".join(open("/proc/loadavg").read().split()[:3])
    except OSError:
        return "?"


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def today() -> str:
    return datetime.date.today().isoformat()


def update_benchmarks_md(section: str, body: str):
    """Replace (or append) the section ``## {section}`` of BENCHMARKS.md with ``body``."""
    path = ROOT / "BENCHMARKS.md"
    header = "# Benchmarks\n\nMeasured numbers only, each with its command, date and machine.\n"
    text = path.read_text() if path.exists() else header
    block = f"## {section}\n\n{body.strip()}\n"
    pat = re.compile(rf"^## {re.escape(section)}\n.*?(?=^## |\Z)", re.S | re.M)
    if pat.search(text):
        text = pat.sub(block + "\n", text)
    else:
        text = text.rstrip() + "\n\n" + block
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
