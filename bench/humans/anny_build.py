"""The anny body model's first build (an empty cache), as `load_anny_model` does it (its MakeHuman targets parsed in
one numpy call per file) beside anny's own target readers, each in its own process into its own empty cache dir,
rows interleaved; wall and CPU seconds (user + sys of the process). Then whether the two caches hold equal tensors.

    python -m bench.humans.anny_build [--rounds 1] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import write_result

BUILDS = {
    "product (load_anny_model)": "from services.humans.body.anny import load_anny_model; load_anny_model(Path(sys.argv[1]))",
    "anny's own readers": ("import anny; from services.humans.body.anny import _anny_cache, _build_lock\n"
                           "with _build_lock(Path(sys.argv[1])), _anny_cache(Path(sys.argv[1])): "
                           "anny.Anny(skinning_method='lbs')"),
}


def timed_build(code: str, cache: Path) -> dict:
    cache.mkdir(parents=True)
    before, t0 = os.times(), time.perf_counter()
    subprocess.run([sys.executable, "-c", f"import sys\nfrom pathlib import Path\n{code}", str(cache)], check=True,
                   cwd=Path(__file__).resolve().parents[2])
    after = os.times()
    cpu = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    return {"wall_s": time.perf_counter() - t0, "cpu_s": cpu}


def same_caches(a: Path, b: Path) -> bool:
    """Every tensor of every safetensors file of cache `a` equal to `b`'s."""
    import torch
    from safetensors.torch import load_file

    files = sorted(p.relative_to(a) for p in a.rglob("*.safetensors"))
    if not files or files != sorted(p.relative_to(b) for p in b.rglob("*.safetensors")):
        return False
    for f in files:
        ta, tb = load_file(a / f), load_file(b / f)
        if ta.keys() != tb.keys() or not all(torch.equal(ta[k], tb[k]) for k in ta):
            return False
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    rows: dict[str, list[dict]] = {name: [] for name in BUILDS}
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="anny_build_") as tmp:
        for r in range(args.rounds):
            for k, (name, code) in enumerate(BUILDS.items()):
                rows[name].append(timed_build(code, Path(tmp) / f"{r}_{k}"))
        equal = same_caches(Path(tmp) / "0_0", Path(tmp) / "0_1")
    print(f"{'first anny build':<30}{'wall s':>10}{'cpu s':>10}")
    for name, runs in rows.items():
        wall, cpu = (sum(x[key] for x in runs) / len(runs) for key in ("wall_s", "cpu_s"))
        print(f"{name:<30}{wall:>10.1f}{cpu:>10.1f}")
    print(f"caches equal tensor for tensor: {equal}  (load average before {load:.1f}, after {os.getloadavg()[0]:.1f})")
    write_result({"rows": rows, "caches_equal": equal, "load_before": load, "load_after": os.getloadavg()[0]},
                 args.out, "humans_anny_build")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
