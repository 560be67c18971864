"""Episodes per second: one mp-infer run against the Ray driver with 1 and
2 workers, on the same logs and library, alternately, and Ray's overhead
per task (a task that does nothing, and the in-task time against the wall).

usage: python python/bench/ray_throughput.py BIN_DIR [--tests 20] [--demos 10] [--rounds 2]
"""

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import matchpolicy as mp
from matchpolicy import ray_infer


def main():
    p = argparse.ArgumentParser()
    p.add_argument("bin_dir")
    p.add_argument("--task", default="phone-on-base")
    p.add_argument("--tests", type=int, default=20)
    p.add_argument("--demos", type=int, default=10)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--rounds", type=int, default=2)
    a = p.parse_args()
    root = Path(tempfile.mkdtemp(prefix="mp-ray-bench-"))
    demos = mp.generate(a.task, root / "demos", episodes=a.demos, seed=0)
    logs = mp.generate(a.task, root / "test", episodes=a.tests, seed=1000)
    mp.ingest(demos, root / "lib")
    lib_mb = sum(f.stat().st_size for f in (root / "lib").rglob("*.parquet")) / 1e6
    rows = {"mp-infer": [], "ray, 1 worker": [], "ray, 2 workers": []}
    for r in range(a.rounds):
        t = time.perf_counter()
        subprocess.run(
            [Path(a.bin_dir) / "mp-infer", "--library", root / "lib", "--seeds", str(a.seeds),
             "--out", root / "cli.parquet", *logs],
            check=True, capture_output=True,
        )
        rows["mp-infer"].append(time.perf_counter() - t)
        for n, name in [(1, "ray, 1 worker"), (2, "ray, 2 workers")]:
            t = time.perf_counter()
            code = ray_infer.main(["--library", str(root / "lib"), "--out", str(root / f"ray{n}"),
                                   "--seeds", str(a.seeds), "--num-cpus", str(n), "--quiet", *logs])
            assert code == 0
            rows[name].append(time.perf_counter() - t)
    import ray

    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False)
    noop = ray.remote(num_cpus=1)(lambda: None)
    ray.get([noop.remote() for _ in range(20)])  # workers up
    t = time.perf_counter()
    ray.get([noop.remote() for _ in range(200)])
    per_noop = (time.perf_counter() - t) / 200
    ray.shutdown()
    print(f"{a.tests} logs of {a.task}, {a.demos} demos x {a.seeds} seeds, library {lib_mb:.1f} MB, "
          f"best of {a.rounds} (wall includes Ray's start and the library's broadcast):")
    print(f"{'runner':16} {'wall s':>8} {'episodes/s':>11}")
    for name, ts in rows.items():
        best = min(ts)
        print(f"{name:16} {best:8.2f} {a.tests / best:11.2f}")
    print(f"a no-op Ray task: {per_noop * 1e3:.2f} ms each (200 tasks on 2 workers)")


if __name__ == "__main__":
    sys.exit(main())
