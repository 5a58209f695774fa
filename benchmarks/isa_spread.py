"""Spread of the reference-fixture comparisons over instruction sets and thread counts.

The parity tests (tests/test_guidance_parity.py, tests/test_mvdream_reference.py) compare
our outputs with outputs stored by another machine. Their bounds must hold on any x86-64
CPU: this script runs every comparison the tests make (each module's ``MEASUREMENTS``) in a
child process per configuration

    ISA ∈ {default, avx2, avx512, native} × threads ∈ {1, 2}

with ``ATEN_CPU_CAPABILITY`` set and MKL / oneDNN capped to match (``native``: nothing set,
what ``make test`` runs), checks in the child that the caps took effect, and prints each
quantity's error per configuration, the largest, the test's bound and bound / largest.

    python benchmarks/isa_spread.py            # table
    python benchmarks/isa_spread.py --json     # machine-readable, with the CPU and date
    python benchmarks/isa_spread.py --isa avx2 --threads 1   # one configuration

A configuration whose ISA the CPU lacks is skipped (torch would fall back silently).
MKL honours ``MKL_ENABLE_INSTRUCTIONS`` on Intel CPUs only; on others the child reports
whether its matrix products changed bits between caps (``mkl_gemm_digest``).
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEST_MODULES = ("test_guidance_parity", "test_mvdream_reference")

#: ISA name → (ATEN_CPU_CAPABILITY, MKL_ENABLE_INSTRUCTIONS, ONEDNN_MAX_CPU_ISA, cpuinfo flag)
ISAS: dict[str, tuple[str, str, str, str]] = {
    "default": ("default", "SSE4_2", "SSE41", "sse4_2"),
    "avx2": ("avx2", "AVX2", "AVX2", "avx2"),
    "avx512": ("avx512", "AVX512", "AVX512_CORE", "avx512f"),
}
#: what torch.backends.cpu.get_cpu_capability() says under each cap
CAPABILITY_NAME = {"default": "DEFAULT", "avx2": "AVX2", "avx512": "AVX512"}
ISA_VARS = ("ATEN_CPU_CAPABILITY", "MKL_ENABLE_INSTRUCTIONS", "ONEDNN_MAX_CPU_ISA")


def cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    match = re.search(r"^flags\s*:\s*(.*)$", text, re.M)
    return set(match.group(1).split()) if match else set()


def isa_env(isa: str) -> dict[str, str]:
    """The environment variables that cap torch, MKL and oneDNN to ``isa`` (none: native)."""
    if isa == "native":
        return {}
    aten, mkl, onednn, _flag = ISAS[isa]
    return {
        "ATEN_CPU_CAPABILITY": aten,
        "MKL_ENABLE_INSTRUCTIONS": mkl,
        "ONEDNN_MAX_CPU_ISA": onednn,
    }


# ----------------------------------------------------------------------- child
def _onednn_isa_probe() -> str:
    """The oneDNN implementation a small float32 convolution dispatches to (its verbose
    line, e.g. ``jit:avx2``), read from a grandchild's stdout: verbose output is C-level."""
    code = (
        "import torch\n"
        "with torch.backends.mkldnn.verbose(torch.backends.mkldnn.VERBOSE_ON):\n"
        "    torch.nn.functional.conv2d(torch.randn(1, 32, 32, 32), torch.randn(32, 32, 3, 3))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    for line in out.splitlines():
        if ",convolution," in line and ",exec," in line:
            return line.split(",convolution,")[1].split(",")[0]
    return "none (no oneDNN convolution)"


def _mkl_gemm_digest() -> str:
    """A digest of one MKL sgemm's bits: equal digests under two caps, same code path."""
    import torch

    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(96, 160, generator=g), torch.randn(160, 80, generator=g)
    return hashlib.sha256((a @ b).numpy().tobytes()).hexdigest()[:12]


def child(threads: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    sys.path.insert(0, str(ROOT / "tests"))
    import importlib

    info = {
        "capability": torch.backends.cpu.get_cpu_capability(),
        "onednn_convolution": _onednn_isa_probe(),
        "mkl_gemm_digest": _mkl_gemm_digest(),
        "threads": torch.get_num_threads(),
        "env": {k: os.environ.get(k) for k in ISA_VARS},
    }
    results: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in TEST_MODULES:
            module = importlib.import_module(name)
            for label, (measure, _bounds) in module.MEASUREMENTS.items():
                torch.manual_seed(0)
                work = Path(tmp) / re.sub(r"[^\w.-]", "_", label)
                work.mkdir()
                results[label] = measure(work)
    return {"info": info, "errors": results}


# ----------------------------------------------------------------------- parent
def bounds() -> dict[str, dict[str, float]]:
    sys.path.insert(0, str(ROOT / "tests"))
    import importlib

    out: dict[str, dict[str, float]] = {}
    for name in TEST_MODULES:
        module = importlib.import_module(name)
        for label, (_measure, bound) in module.MEASUREMENTS.items():
            out[label] = {**module.QUANTITY_BOUNDS, "*": bound}
    return out


def run_config(isa: str, threads: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ISA_VARS}
    env.update(isa_env(isa))
    env["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT / "src"), *filter(None, [os.environ.get("PYTHONPATH")])]
    )
    proc = subprocess.run(
        [sys.executable, __file__, "--child", "--threads", str(threads)],
        env=env,
        capture_output=True,
        text=True,
    )
    if proc.returncode:
        raise SystemExit(f"child {isa}/{threads} failed:\n{proc.stderr[-4000:]}")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    got = result["info"]["capability"]
    if isa != "native" and got != CAPABILITY_NAME[isa]:
        raise SystemExit(f"ATEN_CPU_CAPABILITY={isa} did not take effect: torch reports {got}")
    onednn = result["info"]["onednn_convolution"]
    if isa in ("default", "avx2") and "avx512" in onednn:
        raise SystemExit(f"ONEDNN_MAX_CPU_ISA cap for {isa} did not take effect: {onednn}")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--isa", action="append", choices=[*ISAS, "native"])
    parser.add_argument("--threads", type=int, action="append")
    parser.add_argument(
        "--docstring", action="store_true", help="one table per comparison, for the tests"
    )
    parser.add_argument("--load", type=Path, help="format a saved --json report, run nothing")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.threads[0])))
        return
    if args.load:
        report = json.loads(args.load.read_text())
        print_docstrings(report) if args.docstring else print_table(report)
        return
    flags = cpu_flags()
    isas = args.isa or [*ISAS, "native"]
    skipped = [i for i in isas if i != "native" and ISAS[i][3] not in flags]
    isas = [i for i in isas if i not in skipped]
    configs = [(isa, n) for isa in isas for n in (args.threads or [1, 2])]
    runs = {f"{isa}/{n}": run_config(isa, n) for isa, n in configs}
    limits = bounds()
    rows = []
    for label, quantities in next(iter(runs.values()))["errors"].items():
        for quantity in quantities:
            errors = {c: r["errors"][label][quantity] for c, r in runs.items()}
            bound = limits[label].get(quantity, limits[label].get("*"))
            largest = max(errors.values())
            rows.append(
                {
                    "comparison": label,
                    "quantity": quantity,
                    "errors": errors,
                    "max": largest,
                    "bound": bound,
                    "bound_over_max": bound / largest if largest else None,
                }
            )
    from textmesh4d.doctor import cpu_name

    report = {
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": cpu_name(),
        "cpu_avx512f": "avx512f" in flags,
        "skipped_isas": skipped,
        "configs": {c: r["info"] for c, r in runs.items()},
        "rows": rows,
    }
    if args.json:
        print(json.dumps(report, indent=1))
    elif args.docstring:
        print_docstrings(report)
    else:
        print_table(report)
    low = [r for r in rows if r["bound_over_max"] is not None and r["bound_over_max"] < 4]
    if low:
        names = [f"{r['comparison']}:{r['quantity']}" for r in low]
        raise SystemExit(f"bound(s) under 4× the largest error: {names}")


def print_docstrings(report: dict) -> None:
    """Per comparison: max error per ISA/threads and the bound, as the tests' docstrings
    quote them."""
    avx512 = "AVX-512" if report["cpu_avx512f"] else "no AVX-512"

    def same_as_capped(name: str) -> bool:  # native/n: the best ISA's column, uncapped
        best = next(
            (
                f"{i}/{name[7:]}"
                for i in ("avx512", "avx2")
                if f"{i}/{name[7:]}" in report["configs"]
            ),
            None,
        )
        return best is not None and all(
            r["errors"][name] == r["errors"][best] for r in report["rows"]
        )

    names = [n for n in report["configs"] if not (n.startswith("native/") and same_as_capped(n))]
    note = "" if len(names) == len(report["configs"]) else " (uncapped: the same)"
    by_comparison: dict[str, list[dict]] = {}
    for row in report["rows"]:
        by_comparison.setdefault(row["comparison"], []).append(row)
    for label, rows in by_comparison.items():
        print(f"--- {label}")
        print(
            f"    isa_spread.py, {report['date'][:10]}, {report['cpu']} ({avx512}); cap/threads{note}:"
        )
        width = max(len(r["quantity"]) for r in rows)
        print("    " + " " * width + " " + " ".join(f"{n:>8s}" for n in names) + "   bound")
        for r in rows:
            cells = " ".join(f"{r['errors'][n]:8.1e}" for n in names)
            print(f"    {r['quantity']:{width}s} {cells}  {r['bound']:6.0e}")


def print_table(report: dict) -> None:
    rows = report["rows"]
    print(f"{report['date']}  {report['cpu']}  (skipped: {report['skipped_isas'] or 'none'})")
    for c, info in report["configs"].items():
        print(
            f"  {c:10s} torch {info['capability']:8s} oneDNN conv {info['onednn_convolution']:22s}"
            f" MKL sgemm digest {info['mkl_gemm_digest']}"
        )
    names = list(report["configs"])
    print("| comparison | quantity | " + " | ".join(names) + " | max | bound | bound/max |")
    print("|---|---|" + "---:|" * (len(names) + 3))
    for row in rows:
        cells = " | ".join(f"{row['errors'][c]:.1e}" for c in names)
        ratio = f"{row['bound_over_max']:.0f}×" if row["bound_over_max"] else "0 measured"
        print(
            f"| {row['comparison']} | {row['quantity']} | {cells} | {row['max']:.1e} |"
            f" {row['bound']:.0e} | {ratio} |"
        )


if __name__ == "__main__":
    main()
