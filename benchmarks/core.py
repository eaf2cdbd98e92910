"""Speed and memory of the NECSA core against a plain Python version of the authors' scheme.

Run:  python benchmarks/core.py [--steps 1000000] [--plain-steps 200000] [--out benchmarks/results/core.json]
      python benchmarks/core.py --lookups-only --out benchmarks/results/core_lookups.json

Both implementations process the same generated traces (smooth AR(1) state-action vectors),
one after the other in this one process, so the ratio compares like with like. The plain scheme
is the authors' data layout: a string key per cell (the mixed-radix integer as text), patterns
joined with "-", a dict of dicts as memory, a Python loop per step (numpy for the projection, as
the authors do), with this project's arithmetic (every occurrence counts, fresh scores, a running
sum for the mean score) so that both compute the same revised rewards, which is checked.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from necsa import Necsa


class AuthorsScheme:
    def __init__(self, low, high, grid, order, epsilon, projection=None):
        self.grid, self.order, self.epsilon, self.projection = grid, order, epsilon, projection
        if projection is not None:
            a, b = low[:, None] * projection, high[:, None] * projection
            low, high = np.minimum(a, b).sum(0), np.maximum(a, b).sum(0)
        self.low = [float(v) for v in low]
        self.width = [float((u - lo) / grid) or 1.0 for lo, u in zip(low, high, strict=True)]
        self.memory: dict[str, dict[str, float]] = {}
        self.g_min, self.g_max, self.sum_avg = math.inf, -math.inf, 0.0

    def cell(self, row) -> str:
        if self.projection is not None:
            row = np.dot(row, self.projection)
        key = 0
        for k, v in enumerate(row.tolist()):
            i = min(max(math.floor((v - self.low[k]) / self.width[k]), 0), self.grid - 1)
            key += i * self.grid**k
        return str(key)

    def process_episode(self, xs, rewards) -> list[float]:
        cells = [self.cell(row) for row in xs]
        keys = ["-".join(cells[t : t + self.order]) for t in range(len(cells) - self.order + 1)]
        revised = rewards.tolist()
        span = self.g_max - self.g_min
        if span > 0 and self.memory:
            c_bar = (self.sum_avg / len(self.memory) - self.g_min) / span
            for t, k in enumerate(keys):
                e = self.memory.get(k)
                if e is not None:
                    c = min(1.0, max(0.0, (e["sum"] / e["count"] - self.g_min) / span))
                    revised[t] += self.epsilon * (c - c_bar)
        g = math.fsum(rewards.tolist())
        self.g_min, self.g_max = min(self.g_min, g), max(self.g_max, g)
        for k in keys:
            e = self.memory.get(k)
            if e is None:
                self.memory[k] = {"sum": g, "count": 1}
                self.sum_avg += g
            else:
                old = e["sum"] / e["count"]
                e["sum"] += g
                e["count"] += 1
                self.sum_avg += e["sum"] / e["count"] - old
        return revised


def traces(n_episodes, length, obs_dim, act_dim, obs_scale, act_high, seed):
    """Smooth state-action episodes: AR(1) observations, tanh-squashed AR(1) actions."""
    rng = np.random.default_rng(seed)
    for _ in range(n_episodes):
        noise = rng.normal(size=(length, obs_dim + act_dim))
        x = np.empty_like(noise)
        x[0] = noise[0]
        for t in range(1, length):
            x[t] = 0.95 * x[t - 1] + 0.31 * noise[t]
        x[:, :obs_dim] *= obs_scale
        x[:, obs_dim:] = act_high * np.tanh(x[:, obs_dim:])
        r = 1.0 + 0.1 * x[:, 0] - 0.01 * (x[:, obs_dim:] ** 2).sum(1)
        yield x, r


def time_lookups(core: Necsa, batches: np.ndarray) -> float:
    """Microseconds per ``core.deltas`` call over the rows of ``batches`` (after 20 warm-up calls)."""
    for b in batches[:20]:
        core.deltas(b)
    t0 = time.perf_counter()
    for b in batches:
        core.deltas(b)
    return (time.perf_counter() - t0) / len(batches) * 1e6


def deep_size(obj, seen=None) -> int:
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    size = sys.getsizeof(obj)
    if isinstance(obj, dict):
        size += sum(deep_size(k, seen) + deep_size(v, seen) for k, v in obj.items())
    return size


def measure_suite(name, obs_dim, act_dim, obs_bound, act_high, grid, order, projection_dim, steps, plain_steps, seed):
    length = 1000
    low = np.concatenate([-obs_bound * np.ones(obs_dim), -act_high * np.ones(act_dim)])
    high = -low
    core = Necsa(low, high, grid=grid, order=order, epsilon=1.0, projection_dim=projection_dim, seed=seed)
    plain = AuthorsScheme(low, high, grid, order, 1.0, core.abstraction.projection)
    n_eps = steps // length
    n_plain = plain_steps // length
    t_core = t_core_head = t_plain = 0.0
    max_diff = 0.0
    gen = traces(n_eps, length, obs_dim, act_dim, obs_bound / 4, act_high, seed)
    for i, (x, r) in enumerate(tqdm(gen, total=n_eps, desc=name, unit="ep", leave=False)):
        t0 = time.perf_counter()
        got = core.process_episode(x, r)
        dt = time.perf_counter() - t0
        t_core += dt
        if i < n_plain:
            t_core_head += dt
            t0 = time.perf_counter()
            want = plain.process_episode(x, r)
            t_plain += time.perf_counter() - t0
            max_diff = max(max_diff, float(np.abs(got - np.asarray(want)).max()))
    n_patterns_run = len(core.memory)
    # lookup batches of 256 keys (the replay-buffer path), half known, half unknown
    rng = np.random.default_rng(seed)
    st = core.memory.state()
    known = st.keys[rng.integers(0, st.keys.shape[0], size=(200, 128))]
    unknown = rng.integers(0, 2**63, size=(200, 128)).astype(np.uint64)
    batches = np.concatenate([known, unknown], axis=1)
    lookup_us = time_lookups(core, batches)
    return {
        "suite": name,
        "dims": f"{obs_dim}+{act_dim}" + (f" -> {projection_dim}" if projection_dim else ""),
        "grid": grid,
        "order": order,
        "steps": n_eps * length,
        "core_us_per_step": t_core / (n_eps * length) * 1e6,
        "plain_steps": n_plain * length,
        "core_us_per_step_same_steps": t_core_head / max(1, n_plain * length) * 1e6,
        "plain_us_per_step": t_plain / max(1, n_plain * length) * 1e6,
        "speedup": t_plain / t_core_head if t_core_head else float("nan"),
        "max_abs_difference": max_diff,
        "patterns_after_run": n_patterns_run,
        "core_bytes_per_pattern_after_run": core.memory.nbytes / max(1, n_patterns_run),
        "plain_bytes_per_pattern_after_run": deep_size(plain.memory) / max(1, len(plain.memory)) if n_plain else None,
        "lookup_256_us": lookup_us,
    }


def memory_at_one_million(order=3, seed=0):
    """Bytes per pattern and lookup time with exactly 1M stored patterns, for both layouts."""
    rng = np.random.default_rng(seed)
    core = Necsa(-np.ones(2), np.ones(2), grid=5, order=order)
    for _ in range(1000):
        core.memory.add_episode(rng.integers(0, 2**63, size=1000).astype(np.uint64), float(rng.normal()))
    n = len(core.memory)
    keys = core.memory.state().keys
    batches = keys[rng.integers(0, n, size=(500, 256))]
    lookup_us = time_lookups(core, batches)
    # the authors' dict of dicts with 1M keys of three joined Hopper-sized cell strings
    cells = rng.integers(0, 5**14, size=(n, order))
    d = {"-".join(map(str, row)): {"sum": float(i), "count": 1} for i, row in enumerate(cells.tolist())}
    plain_bytes = deep_size(d) / len(d)
    return {
        "patterns": n,
        "core_bytes_per_pattern": core.memory.nbytes / n,
        "plain_bytes_per_pattern": plain_bytes,
        "lookup_256_us": lookup_us,
    }


def measure_lookups(rounds: int = 7, seed: int = 0) -> dict:
    """A lookup of 256 keys at exactly 1M patterns, side by side in one process, rounds interleaved:
    ``Necsa.deltas`` with the compiled kernels, ``Necsa.deltas`` on the numpy path (the reference),
    and ``np.searchsorted`` of the same keys in the sorted stored keys (a plain binary search, which
    returns positions only). Two kinds of batch: all stored keys (as :func:`memory_at_one_million`),
    and half stored, half unknown (the replay buffer's mix early on). Each round times 500 batches
    drawn at random from the 1M keys (cold memory); the median over rounds is kept."""
    import necsa.core.memory as memory_module
    from necsa.core._kernels import kernels

    if kernels() is None:
        raise SystemExit("the compiled lookups need numba: pip install -e '.[fast]' (or unset NECSA_NUMBA=0)")
    rng = np.random.default_rng(seed)
    core = Necsa(-np.ones(2), np.ones(2), grid=5, order=3)
    for _ in range(1000):
        core.memory.add_episode(rng.integers(0, 2**63, size=1000).astype(np.uint64), float(rng.normal()))
    keys = core.memory.state().keys
    stored = np.sort(keys)
    n = keys.shape[0]
    batches = {"stored": keys[rng.integers(0, n, size=(500, 256))]}
    mixed = keys[rng.integers(0, n, size=(500, 256))]
    mixed[:, ::2] = rng.integers(0, 2**63, size=(500, 128)).astype(np.uint64)
    batches["half unknown"] = mixed
    numpy_path = lambda: None  # noqa: E731
    compiled = memory_module.kernels

    def time_it(fn, b) -> float:
        for x in b[:20]:
            fn(x)
        t0 = time.perf_counter()
        for x in b:
            fn(x)
        return (time.perf_counter() - t0) / len(b) * 1e6

    out: dict = {"patterns": n, "rounds": rounds}
    for kind, b in batches.items():
        t: dict[str, list[float]] = {"compiled": [], "numpy": [], "searchsorted": []}
        for _ in range(rounds):
            memory_module.kernels = compiled
            t["compiled"].append(time_it(core.deltas, b))
            memory_module.kernels = numpy_path
            t["numpy"].append(time_it(core.deltas, b))
            memory_module.kernels = compiled
            t["searchsorted"].append(time_it(lambda x: np.searchsorted(stored, x), b))
        med = {k: float(np.median(v)) for k, v in t.items()}
        out[kind] = {
            "us_median": med,
            "us_all": t,
            "compiled_over_searchsorted": med["compiled"] / med["searchsorted"],
            "numpy_over_compiled": med["numpy"] / med["compiled"],
        }
    return out


def print_lookups(m: dict) -> None:
    for kind in ("stored", "half unknown"):
        r = m[kind]["us_median"]
        print(
            f"lookup of 256 keys at {m['patterns']} patterns ({kind}): compiled {r['compiled']:.1f} us, numpy path "
            f"{r['numpy']:.1f} us, np.searchsorted {r['searchsorted']:.1f} us; compiled / searchsorted "
            f"{m[kind]['compiled_over_searchsorted']:.2f}, numpy / compiled {m[kind]['numpy_over_compiled']:.1f}x "
            f"(medians of {m['rounds']} rounds)"
        )


# SPEC 8 and 10 settings, each on its own, against the default (sections 1-7)
VARIANTS = {
    "default": {},
    "score_range=0,1000": {"score_range": (0.0, 1000.0)},
    "baseline=behaviour": {"baseline": "behaviour"},
    "baseline=episode": {"baseline": "episode"},
    "form=potential": {"form": "potential"},
    "backoff": {"backoff": True},
    "prior=1": {"prior": 1.0},
    "capacity=100000": {"capacity": 100_000},  # SPEC 11: a third of the patterns the traces make
}


def measure_variants(steps: int, seed: int = 0, repeats: int = 3, settings: list[str] | None = None) -> list[dict]:
    """us per env step and bytes per pattern of each setting on the Hopper-like traces.

    Every core processes the same episodes, in turn within each episode (the order rotated from
    one episode to the next), so the ratios to the default compare like with like. The whole
    sequence runs ``repeats`` times with fresh cores, and each episode's time is its fastest pass
    (as ``timeit`` takes the minimum): on a loaded machine one pass's ratios vary by +-0.1.
    ``settings``: the ones to measure beside the default (all of ``VARIANTS`` by default); with
    fewer, the cores share the CPU's caches with fewer others.
    """
    obs_dim, act_dim, obs_bound, act_high, length = 11, 3, 10.0, 1.0, 1000
    low = np.concatenate([-obs_bound * np.ones(obs_dim), -act_high * np.ones(act_dim)])
    n_eps = steps // length
    episodes = list(traces(n_eps, length, obs_dim, act_dim, obs_bound / 4, act_high, seed))
    names = ["default"] + [n for n in VARIANTS if n != "default" and (settings is None or n in settings)]
    times = {n: np.full((repeats, n_eps), np.inf) for n in names}
    bar = tqdm(total=repeats * n_eps, desc="variants", unit="ep", leave=False)
    for rep in range(repeats):
        cores = {n: Necsa(low, -low, grid=5, order=3, epsilon=1.0, seed=seed, **VARIANTS[n]) for n in names}
        for i, (x, r) in enumerate(episodes):
            k = (i + rep) % len(names)
            for name in names[k:] + names[:k]:
                t0 = time.perf_counter()
                cores[name].process_episode(x, r)
                times[name][rep, i] = time.perf_counter() - t0
            bar.update()
    bar.close()
    seconds = {n: float(t.min(axis=0).sum()) for n, t in times.items()}
    base_t, base_b = seconds["default"], cores["default"].memory.nbytes / len(cores["default"].memory)
    out = []
    for name, core in cores.items():
        per = core.memory.nbytes / len(core.memory)  # all tables' bytes per order-m pattern
        out.append({
            "setting": name,
            "us_per_step": seconds[name] / (n_eps * length) * 1e6,
            "repeats": repeats,
            "time_ratio": seconds[name] / base_t,
            "patterns": len(core.memory),
            "patterns_all_orders": sum(core.memory.table_sizes()),
            "bytes_per_pattern": per,
            "memory_ratio": per / base_b,
        })  # fmt: skip
    return out


def measure_auto(steps: int, calibration_steps: int = 10_000, seed: int = 0) -> dict:
    """The auto abstraction (SPEC 12) on the Hopper-like traces: the calibration's time (choosing and
    replaying, in the episode that ends it) and the time per step after it, beside the default core
    on the same episodes."""
    obs_dim, act_dim, obs_bound, act_high, length = 11, 3, 10.0, 1.0, 1000
    low = np.concatenate([-obs_bound * np.ones(obs_dim), -act_high * np.ones(act_dim)])
    auto = Necsa(low, -low, grid=5, order=3, projection_dim="auto", calibration_steps=calibration_steps, seed=seed)
    plain = Necsa(low, -low, grid=5, order=3, seed=seed)
    n_eps = steps // length
    t_calib = t_after = t_plain_after = 0.0
    after = 0
    for x, r in traces(n_eps, length, obs_dim, act_dim, obs_bound / 4, act_high, seed):
        was = auto.calibrating
        t0 = time.perf_counter()
        auto.process_episode(x, r)
        dt = time.perf_counter() - t0
        t1 = time.perf_counter()
        plain.process_episode(x, r)
        dp = time.perf_counter() - t1
        if was and not auto.calibrating:
            t_calib = dt
        elif not was:
            t_after, t_plain_after, after = t_after + dt, t_plain_after + dp, after + x.shape[0]
    cal = auto.calibration
    return {
        "calibration_steps": calibration_steps,
        "calibration_seconds": t_calib,
        "chosen_dim": cal.choice.dim,
        "chosen_hit_rate": cal.choice.hit_rate,
        "steps_after": after,
        "us_per_step_after": t_after / max(after, 1) * 1e6,
        "default_us_per_step_same_steps": t_plain_after / max(after, 1) * 1e6,
    }


def print_variants(rows: list[dict]) -> None:
    for v in rows:
        print(
            f"{v['setting']:20s} {v['us_per_step']:.3f} us/step ({v['time_ratio']:.2f}x), "
            f"{v['bytes_per_pattern']:.1f} B per order-3 pattern ({v['memory_ratio']:.2f}x), "
            f"{v['patterns']} patterns ({v['patterns_all_orders']} in all orders)"
        )


def measure_load(n_patterns: int = 5_000_000, repeats: int = 7, seed: int = 0) -> dict:
    """``Necsa.load`` of a memory of ``n_patterns`` against a plain ``numpy.load`` of the same file's
    arrays, alternating, the median of ``repeats`` of each (the machine's noise is large here)."""
    import tempfile

    rng = np.random.default_rng(seed)
    core = Necsa(-np.ones(2), np.ones(2), grid=5, order=3)
    for _ in range(n_patterns // 100_000):
        core.memory.add_episode(rng.integers(0, 2**63, size=100_000).astype(np.uint64), float(rng.normal()))
    with tempfile.TemporaryDirectory() as d:
        path = core.save(Path(d) / "memory.npz")
        t_load, t_np = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            Necsa.load(path)
            t_load.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            with np.load(path, allow_pickle=False) as f:
                {k: f[k] for k in f.files}
            t_np.append(time.perf_counter() - t0)
        size = path.stat().st_size
    return {
        "patterns": len(core.memory),
        "file_bytes": size,
        "load_seconds_median": float(np.median(t_load)),
        "numpy_load_seconds_median": float(np.median(t_np)),
        "ratio": float(np.median(t_load) / np.median(t_np)),
        "load_seconds_min": float(np.min(t_load)),
        "numpy_load_seconds_min": float(np.min(t_np)),
        "ratio_of_minima": float(np.min(t_load) / np.min(t_np)),
    }


def print_auto(a: dict) -> None:
    print(
        f"auto abstraction: calibration on {a['calibration_steps']} steps took {a['calibration_seconds'] * 1e3:.0f} ms "
        f"(chose {a['chosen_dim']}, hit rate {a['chosen_hit_rate']:.3f}); "
        f"after it {a['us_per_step_after']:.3f} us/step "
        f"against the default's {a['default_us_per_step_same_steps']:.3f} on the same {a['steps_after']} steps"
    )


def print_load(m: dict) -> None:
    print(
        f"Necsa.load of {m['patterns']} patterns ({m['file_bytes'] / 1e6:.0f} MB): {m['load_seconds_median']:.3f} s "
        f"against numpy.load's {m['numpy_load_seconds_median']:.3f} s = {m['ratio']:.2f}x (medians; "
        f"minima {m['load_seconds_min']:.3f} / {m['numpy_load_seconds_min']:.3f} s = {m['ratio_of_minima']:.2f}x)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=1_000_000, help="env steps for the core (default 1M)")
    ap.add_argument("--plain-steps", type=int, default=200_000, help="steps also run by the plain scheme")
    ap.add_argument("--humanoid-plain-steps", type=int, default=50_000)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/core.json"))
    ap.add_argument("--variants-steps", type=int, default=300_000, help="steps per setting of SPEC 8/10")
    ap.add_argument("--variants-only", action="store_true", help="measure only the settings (into --out)")
    ap.add_argument("--variants-repeats", type=int, default=3, help="passes per setting (each episode's fastest)")
    ap.add_argument(
        "--settings",
        nargs="+",
        choices=[n for n in VARIANTS if n != "default"],
        help="measure only these settings beside the default (default: all)",
    )
    ap.add_argument("--load-only", action="store_true", help="measure only Necsa.load of 5M patterns (into --out)")
    ap.add_argument("--lookups-only", action="store_true",
                    help="only the 256-key lookup at 1M patterns (into --out)")  # fmt: skip
    args = ap.parse_args()
    if args.lookups_only:
        lookups = measure_lookups()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        from necsa.experiments.run import _cpu_model

        machine = f"{_cpu_model()}, {os.cpu_count()} cores, python {platform.python_version()}, numpy {np.__version__}"
        args.out.write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "machine": machine, "lookups": lookups},
                                       indent=2))  # fmt: skip
        print_lookups(lookups)
        print(f"wrote {args.out}")
        return
    if args.load_only:
        load = measure_load()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "load": load}, indent=2))
        print_load(load)
        print(f"wrote {args.out}")
        return
    if args.variants_only:
        rows = measure_variants(args.variants_steps, repeats=args.variants_repeats, settings=args.settings)
        auto = measure_auto(args.variants_steps)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        out = {"date": time.strftime("%Y-%m-%d"), "variants": rows, "auto_abstraction": auto}
        args.out.write_text(json.dumps(out, indent=2))
        print_variants(rows)
        print_auto(auto)
        print(f"wrote {args.out}")
        return
    results = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}",
        "numpy": np.__version__,
        "suites": [
            measure_suite("hopper", 11, 3, 10.0, 1.0, 5, 3, None, args.steps, args.plain_steps, 0),
            measure_suite("humanoid", 348, 17, 6.0, 0.4, 6, 3, 24, args.steps, args.humanoid_plain_steps, 0),
        ],
        "one_million_patterns": memory_at_one_million(),
        "variants": measure_variants(args.variants_steps, repeats=args.variants_repeats),
        "auto_abstraction": measure_auto(args.variants_steps),
        "load": measure_load(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    for s in results["suites"]:
        print(
            f"{s['suite']:9s} {s['dims']:>12s}: core {s['core_us_per_step']:.3f} us/step over {s['steps']} steps; "
            f"same {s['plain_steps']} steps: core {s['core_us_per_step_same_steps']:.3f} vs plain "
            f"{s['plain_us_per_step']:.2f} us/step = {s['speedup']:.0f}x; "
            f"{s['patterns_after_run']} patterns; lookup of 256 keys {s['lookup_256_us']:.1f} us; "
            f"max |difference| {s['max_abs_difference']:.1e}"
        )
    m = results["one_million_patterns"]
    print(
        f"at {m['patterns']} patterns: core {m['core_bytes_per_pattern']:.1f} B/pattern, "
        f"authors' dict of dicts {m['plain_bytes_per_pattern']:.0f} B/pattern; "
        f"lookup of 256 keys {m['lookup_256_us']:.1f} us"
    )
    print_variants(results["variants"])
    print_auto(results["auto_abstraction"])
    print_load(results["load"])
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
