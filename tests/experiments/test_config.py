"""TrainConfig: settings routed to their owners, resolved when made, and every record shape read back."""

from __future__ import annotations

import dataclasses
import json
import subprocess
from pathlib import Path

import pytest

from necsa.experiments.config import OWN, TrainConfig, config_from_record, load_config, settings_diff

ROOT = Path(__file__).resolve().parents[2]
RECORDS = sorted((ROOT / "benchmarks" / "results").rglob("config.json"))


def test_the_repository_holds_records_of_both_shapes():
    assert len(RECORDS) > 100  # the committed runs (a report is rebuilt from them)


@pytest.mark.parametrize("path", RECORDS, ids=lambda p: str(p.parent.relative_to(ROOT / "benchmarks" / "results")))
def test_every_committed_record_reads_back_with_its_values(path):
    """A record of any shape a version of necsa wrote (flat with every method's settings, or nested
    by owner) reads back; every setting the run reads has the value recorded, and the record it
    would write now reads back as the same config."""
    record = json.loads(path.read_text())
    config = load_config(path.parent)
    recorded = dict(record)
    for part in record.get("settings", {}).values():
        recorded.update(part)
    for k, v in json.loads(json.dumps(config.flat())).items():
        if k in recorded and k != "out" and not (k == "score_range" and recorded[k] is None and v == "seen"):
            assert recorded[k] == v, k
    assert config_from_record(config.to_record()) == config


def test_no_committed_file_holds_a_path_of_the_machine_that_wrote_it():
    listed = subprocess.run(["git", "ls-files", "benchmarks/results", "docs", "README.md", "BENCHMARKS.md"],
                            cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()  # fmt: skip
    bad = []
    for name in listed:
        path = ROOT / name
        if path.suffix in (".json", ".md", ".csv", ".txt", ".toml") and path.is_file():
            text = path.read_text(errors="replace")
            bad += [name for marker in ('"/work/', '"/home/', '"/tmp/', "/Users/") if marker in text]
    assert not bad, sorted(set(bad))


def test_a_new_record_is_nested_by_owner_and_holds_no_path(tmp_path):
    config = TrainConfig.make(env="Hopper-v5", method="emac", out=str(tmp_path / "r"))
    record = config.to_record()
    assert set(record["settings"]) == {"ddpg", "emac"}
    assert record["settings"]["emac"] == {"emac_alpha": 0.05, "emac_k": 2, "emac_beta": 0.1, "emac_key_dim": 4}
    assert "grid" not in json.dumps(record)  # NECSA's settings are NECSA's runs' only
    plain = TrainConfig.make(env="Hopper-v5", method="none").to_record()
    assert set(plain["settings"]) == {"td3"}


def test_flat_settings_route_to_their_owner_and_others_are_refused_by_name():
    c = TrainConfig.make(env="Hopper-v5", grid=7, learning_rate=1e-3, steps=5000)
    assert (c.method_settings.grid, c.backbone_settings.learning_rate, c.steps) == (7, 1e-3, 5000)
    with pytest.raises(ValueError, match="--grid is read by --method necsa, --method necsa-critic, not by this run"):
        TrainConfig.make(env="Hopper-v5", method="gem", grid=7)
    with pytest.raises(ValueError, match="--exploration-noise is read by --algo td3, --algo ddpg, not by this run"):
        TrainConfig.make(env="ALE/Pong-v5", algo="dqn", exploration_noise=0.2)
    with pytest.raises(ValueError, match="unknown settings grdi; known: "):
        TrainConfig.make(env="Hopper-v5", grdi=7)
    with pytest.raises(ValueError, match="settings of gem: this run is necsa and td3"):
        config_from_record({"env": "Hopper-v5", "settings": {"gem": {"gem_pairing": "paired"}}})


def test_a_config_is_resolved_when_made_and_stays_so():
    """Left at None, a setting takes its owner's default once; a copy (``dataclasses.replace``, as a
    resume with overrides makes) keeps every resolved value, and a given value always wins."""
    c = TrainConfig.make(env="ALE/Pong-v5", algo="dqn", steps=20_000)
    assert (c.backbone_settings.exploration_steps, c.method_settings.mode, c.method_settings.order) == (
        2000,
        "hidden",
        3,
    )
    again = dataclasses.replace(c, steps=40_000, threads=2)
    assert again.backbone_settings == c.backbone_settings and again.method_settings == c.method_settings
    assert settings_diff(c, again) == ["steps"]
    given = TrainConfig.make(env="ALE/Pong-v5", algo="dqn", steps=20_000, exploration_steps=7)
    assert given.backbone_settings.exploration_steps == 7
    assert set(c.flat()) == OWN | set(c.backbone_settings.names()) | set(c.method_settings.names())


def test_the_settings_class_of_another_owner_is_refused():
    from necsa.experiments.methods.emac import EmacSettings

    with pytest.raises(ValueError, match="--method necsa reads NecsaSettings, not EmacSettings"):
        TrainConfig(env="Hopper-v5", method_settings=EmacSettings())
