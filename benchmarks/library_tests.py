"""The libraries' own buffer tests with NECSA's buffers in place of theirs (issue 41).

    python benchmarks/library_tests.py --tianshou ~/src/tianshou           # a checkout of Tianshou
    python benchmarks/library_tests.py --sb3 ~/src/stable-baselines3       # a checkout of SB3
    python benchmarks/library_tests.py --tianshou T --sb3 S --out DIR      # both; DIR holds the records

Each library's buffer test files (Tianshou: ``test/base/test_buffer.py``; SB3:
``tests/test_buffers.py`` and ``tests/test_n_step_replay.py``) run twice, each time in its own
pytest process: once as they are (``theirs``), once with the library's buffer classes replaced, in
the library's modules, by NECSA's (``ours``): for Tianshou ``ReplayBuffer``,
``PrioritizedReplayBuffer``, ``VectorReplayBuffer`` and ``PrioritizedVectorReplayBuffer`` by
:mod:`necsa.adapters.tianshou`'s four; for SB3 ``ReplayBuffer`` and ``NStepReplayBuffer`` by
``NecsaReplayBuffer`` and ``NecsaNStepReplayBuffer`` (also where SB3's off-policy algorithms pick
their default buffer). Each NECSA buffer is given a core with ``epsilon=0`` (so nothing is revised
and every expectation of the library must hold) on one constant feature per step, so that the
buffers take any observation the tests use. The records (``DIR/<library>.json`` and ``.md``) give
each test's outcome both ways, and which tests fail only with NECSA's buffers.

No test file is copied into this repository: the script needs a checkout of each library (the
results in BENCHMARKS name the commits used).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

FILES = {
    "tianshou": ["test/base/test_buffer.py"],
    "sb3": ["tests/test_buffers.py", "tests/test_n_step_replay.py"],
}


def _core():
    import numpy as np

    from necsa import Necsa

    return Necsa(np.zeros(1), np.ones(1), grid=2, order=1, epsilon=0.0)


def _zeros(obs):
    import numpy as np

    return np.zeros((len(obs), 1))


def _defaulted(cls, name: str, **defaults):
    """``cls`` whose NECSA arguments default to an epsilon-0 core on one constant feature, standing in
    for the library's class ``name``."""

    class Defaulted(cls):
        def __init__(self, *args, **kwargs):
            _BUILT[0] += 1
            kwargs.setdefault("necsa", _core())
            for k, v in defaults.items():
                kwargs.setdefault(k, v)
            super().__init__(*args, **kwargs)

    # found in this module by its qualified name, so that pickling (the tests pickle buffers) works; its
    # plain name is the library's, so that the tests' parametrized ids are the same both ways
    Defaulted.__qualname__ = f"Defaulted{cls.__name__}"
    Defaulted.__name__ = name
    Defaulted.__module__ = __name__
    globals()[Defaulted.__qualname__] = Defaulted
    return Defaulted


def patch(library: str) -> None:
    """Put NECSA's buffers in place of the library's, in the modules the tests and the library read."""
    if library == "tianshou":
        import tianshou.data as td

        from necsa.adapters import tianshou as ours

        pairs = {
            "ReplayBuffer": ours.NecsaTianshouReplayBuffer,
            "PrioritizedReplayBuffer": ours.NecsaPrioritizedReplayBuffer,
            "VectorReplayBuffer": ours.NecsaVectorReplayBuffer,
            "PrioritizedVectorReplayBuffer": ours.NecsaPrioritizedVectorReplayBuffer,
        }
        modules = [td]
        kwargs = dict(feature_fn=_zeros)
    else:
        import stable_baselines3.common.buffers as sb
        import stable_baselines3.common.off_policy_algorithm as opa

        from necsa.adapters import sb3 as ours

        pairs = {"ReplayBuffer": ours.NecsaReplayBuffer, "NStepReplayBuffer": ours.NecsaNStepReplayBuffer}
        modules = [sb, opa]
        kwargs = dict(mode="hidden", feature_fn=_zeros)
    for name, cls in pairs.items():
        replacement = _defaulted(cls, name, **kwargs)
        for m in modules:
            if hasattr(m, name):
                _ORIGINALS.append((m, name, getattr(m, name)))
                setattr(m, name, replacement)


_ORIGINALS: list = []  # (module, name, the library's class) for every name patch() replaced
_BUILT = [0]  # NECSA buffers built in this process (so a record shows the patch took effect)


def unpatch_definitions(library: str) -> None:
    """After the test files are imported (they hold NECSA's classes now), give SB3's ``buffers`` module
    its own classes back: its ``DictReplayBuffer`` calls ``super(ReplayBuffer, self)``, which reads the
    module's name at call time. Where the algorithms pick their default buffer stays patched."""
    if library == "sb3":
        import stable_baselines3.common.buffers as sb

        for m, name, cls in _ORIGINALS:
            if m is sb:
                setattr(m, name, cls)


class _Record:
    """A pytest plugin: patches before collection (``ours``) and keeps each test's outcome."""

    def __init__(self, library: str, ours: bool) -> None:
        self.library, self.ours, self.outcomes = library, ours, {}

    def pytest_configure(self, config):  # noqa: ARG002
        if self.ours:
            patch(self.library)

    def pytest_collection_finish(self, session):  # noqa: ARG002
        if self.ours:
            unpatch_definitions(self.library)

    def pytest_runtest_logreport(self, report):
        if report.when == "call" or report.outcome != "passed":
            prev = self.outcomes.get(report.nodeid)
            if prev is None or prev["outcome"] == "passed":
                crash = getattr(report.longrepr, "reprcrash", None)
                msg = crash.message if crash is not None else str(report.longrepr or "").strip()
                msg = msg.splitlines()[0][:300] if msg else ""
                if crash is not None:  # where it failed: the library's own check, or ours
                    msg += f" (at {Path(crash.path).name}:{crash.lineno})"
                self.outcomes[report.nodeid] = {"outcome": report.outcome, "message": msg}


def child(library: str, repo: Path, ours: bool, out: Path) -> int:
    import pytest

    os.chdir(repo)
    sys.path.insert(0, str(repo))
    rec = _Record(library, ours)
    args = [*FILES[library], "-q", "-p", "no:cacheprovider", "-p", "no:randomly", "-o", "addopts="]
    args += ["--rootdir", str(repo), "-W", "ignore"]
    code = pytest.main(args, plugins=[rec])
    lib = sys.modules[{"tianshou": "tianshou", "sb3": "stable_baselines3"}[library]]
    ran = {"necsa_buffers": _BUILT[0], "version": lib.__version__,
           "from_checkout": Path(lib.__file__).resolve().is_relative_to(repo.resolve())}  # fmt: skip
    out.write_text(json.dumps({**ran, "outcomes": rec.outcomes}, indent=1, sort_keys=True) + "\n")
    return int(code)


def commit_of(repo: Path) -> str | None:
    try:
        return subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None


def run_library(library: str, repo: Path, out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    results, built = {}, {}
    for side in ("theirs", "ours"):
        tmp = out / f".{library}-{side}.json"
        cmd = [sys.executable, __file__, "--child", library, str(repo), side, str(tmp.resolve())]
        print("+ " + " ".join(cmd[1:]), flush=True)
        subprocess.call(cmd, env=dict(os.environ, PYTHONPATH=str(repo)))
        got = json.loads(tmp.read_text())
        tmp.unlink()
        results[side], built[side] = got["outcomes"], got["necsa_buffers"]
        code_of = f"{got['version']} from the checkout" if got["from_checkout"] else f"{got['version']}, installed"
    names = sorted(set(results["theirs"]) | set(results["ours"]))
    ok = lambda side, n: results[side].get(n, {}).get("outcome") == "passed"  # noqa: E731
    only_ours = [n for n in names if ok("theirs", n) and not ok("ours", n)]
    record = {
        "library": library,
        "library_code": code_of,  # the library the tests ran against (the checkout's own, on its path)
        "commit": commit_of(repo),
        "files": FILES[library],
        "passed": {side: sum(ok(side, n) for n in names) for side in results},
        "tests": len(names),
        "necsa_buffers_built": built,
        "fail_only_with_necsa": {n: results["ours"].get(n, {}) for n in only_ours},
        "outcomes": {n: {side: results[side].get(n, {}).get("outcome", "absent") for side in results} for n in names},
    }
    (out / f"{library}.json").write_text(json.dumps(record, indent=1) + "\n")
    md_lines = [
        f"# {library} (commit {record['commit']}, code {code_of}): its buffer tests, its buffers and NECSA's",
        "",
        f"Files: {', '.join(FILES[library])}. Passed with the library's buffers: {record['passed']['theirs']} of "
        f"{len(names)}; with NECSA's (epsilon 0): {record['passed']['ours']} ({built['ours']} NECSA buffers "
        "built by the tests and the library).",
        "",
        "| test | theirs | ours |",
        "|---|---|---|",
        *(f"| {n} | {record['outcomes'][n]['theirs']} | {record['outcomes'][n]['ours']} |" for n in names),
        "",
        "Failing only with NECSA's buffers:" if only_ours else "No test fails only with NECSA's buffers.",
        *(f"- {n}: {results['ours'].get(n, {}).get('message', 'not run')}" for n in only_ours),
    ]
    (out / f"{library}.md").write_text("\n".join(md_lines) + "\n")
    print("\n".join(md_lines[2:3] + md_lines[-1 - len(only_ours) :]))
    return record


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        library, repo, side, out = sys.argv[2:6]
        return child(library, Path(repo), side == "ours", Path(out))
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tianshou", type=Path, help="a checkout of Tianshou (its test/ folder)")
    p.add_argument("--sb3", type=Path, help="a checkout of Stable-Baselines3 (its tests/ folder)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/library_tests"))
    args = p.parse_args()
    if not (args.tianshou or args.sb3):
        p.error("give --tianshou and/or --sb3: the path of a checkout of the library")
    for library, repo in (("tianshou", args.tianshou), ("sb3", args.sb3)):
        if repo is None:
            continue
        missing = [f for f in FILES[library] if not (repo / f).is_file()]
        if missing:
            p.error(f"{repo} has no {', '.join(missing)}: give the root of a checkout of {library}")
        run_library(library, repo.resolve(), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
