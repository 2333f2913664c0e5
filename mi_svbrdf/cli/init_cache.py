"""``python -m mi_svbrdf.cli.init_cache``: render shards of the learned initializer's training pool
(:func:`mi_svbrdf.initializers.learned.data.write_shard`), e.g. in parallel processes."""
from __future__ import annotations

from ..initializers.learned.data import SampleConfig, write_shard
from .common import set_variant


def main(argv=None):
    """Fill the cache: ``python -m mi_svbrdf.cli.init_cache CACHE POOL_SEED FIRST_SHARD LAST_SHARD``."""
    import argparse
    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("cache")
    p.add_argument("pool_seed", type=int)
    p.add_argument("first", type=int)
    p.add_argument("last", type=int)
    p.add_argument("--shard-size", type=int, default=50)
    p.add_argument("--res", type=int, default=128)
    p.add_argument("--variant", default="llvm_ad_rgb")
    a = p.parse_args(argv)
    import time
    set_variant(a.variant)
    cfg = SampleConfig(res=a.res)
    for s in range(a.first, a.last + 1):
        t = time.time()
        write_shard(a.cache, a.pool_seed, s, a.shard_size, cfg)
        print(f"shard {s} of pool {a.pool_seed}: {time.time() - t:.1f}s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
