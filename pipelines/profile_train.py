#!/usr/bin/env python3
"""Where a `train` run's CPU time goes: samples it with `perf record` (software clock, so it works
where hardware counters are not exposed) and sums the self time of its functions into buckets.

    python3 pipelines/profile_train.py --samples 3000 -- \
        target/release/train -i out/demo/graphs.parquet --model-dir /tmp/m --preset cpu ...

`--samples` (the training samples the run takes, e.g. its --max-samples) adds CPU milliseconds
per sample. Needs Debian's linux-perf; standard library only otherwise. `make profile-train`
runs it on the demo's graphs as the demo trains.
"""

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time

RATE_HZ = 499

# First match wins; patterns are matched against "dso symbol".
BUCKETS = [
    ("dense products (MKL sgemm, oneDNN)", r"sgemm|gemm|mkldnn|dnnl|jit_avx|brgemm|amx"),
    (
        "threads waking and sleeping (OpenMP, scheduler)",
        r"\[k\] (_raw_spin|finish_task_switch|__?schedule|futex)|libgomp|do_futex",
    ),
    (
        "message passing (scatter, index_add, gather, index_select, sort)",
        r"scatter|index_add|index_select|gather|embedding|radix_sort|sort",
    ),
    (
        "allocation, copies, page faults",
        r"malloc|_int_free|\bfree\b|memmove|memset|memcpy|clear_page|page_fault|mm_fault"
        r"|anonymous_page|unlink_chunk|copy_kernel|direct_copy",
    ),
    (
        "elementwise ops and reductions",
        r"VectorizedLoop|loop_2d|outer_sum|reduce|layer_norm|threshold|cascade_sum|vectorized",
    ),
    (
        "autograd engine, dispatcher",
        r"autograd|Engine|OperatorEntry|Dispatcher|c10::impl|TensorImpl|intrusive|tls_get_addr",
    ),
    ("reading Parquet, building graphs (train's own code)", r"parquet|arrow|defgrasp|^train "),
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, help="training samples the run takes")
    ap.add_argument("--keep", help="keep perf's data file at this path")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- train ARGS")
    a = ap.parse_args()
    cmd = a.command[1:] if a.command[:1] == ["--"] else a.command
    if not cmd:
        print("profile_train: give the train command after --", file=sys.stderr)
        return 2
    if a.keep:
        data = a.keep
    else:
        fd, data = tempfile.mkstemp(suffix=".perf")
        os.close(fd)
    t0 = time.monotonic()
    try:
        rec = subprocess.run(
            ["perf", "record", "-q", "-e", "cpu-clock", "-F", str(RATE_HZ), "-o", data, "--", *cmd]
        )
    except FileNotFoundError:
        print("profile_train: 'perf' not found (Debian's linux-perf)", file=sys.stderr)
        return 2
    wall = time.monotonic() - t0
    try:
        if rec.returncode != 0:
            print(f"profile_train: perf record or the command exited with {rec.returncode}",
                  file=sys.stderr)
            return rec.returncode
        rep = subprocess.run(
            ["perf", "report", "-i", data, "--stdio", "-n", "--no-children", "--sort", "dso,sym",
             "--percent-limit", "0"],
            capture_output=True, text=True, check=True,
        ).stdout
    finally:
        if not a.keep and os.path.exists(data):
            os.unlink(data)
    # rows: "  34.78%   12028  libtorch_cpu.so  [.] symbol"
    share = {}
    for line in rep.splitlines():
        row = re.match(r"\s*[\d.]+%\s+(\d+)\s+(\S+)\s+(.*)", line)
        if not row:
            continue
        what = f"{row.group(2)} {row.group(3)}"
        name = next((b for b, rx in BUCKETS if re.search(rx, what)), "other")
        share[name] = share.get(name, 0) + int(row.group(1))
    total = sum(share.values()) or 1
    cpu_s = total / RATE_HZ
    per = f" over {a.samples} samples" if a.samples else ""
    print(f"wall {wall:.1f} s, about {cpu_s:.1f} CPU s{per}")
    head = "| where | share | CPU s |" + (" CPU ms per sample |" if a.samples else "")
    print(head)
    print("|---|---|---|" + ("---|" if a.samples else ""))
    for name, p in sorted(share.items(), key=lambda kv: -kv[1]):
        s = cpu_s * p / total
        extra = f" {1000 * s / a.samples:.1f} |" if a.samples else ""
        print(f"| {name} | {100 * p / total:.1f} % | {s:.1f} |{extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
