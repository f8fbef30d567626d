"""Campaign resume: a manifest refuses every mismatch; the episode file is append-only and survives SIGKILL."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap

import pytest

from asv_safety import ConfigError
from asv_safety.campaign import EPISODES, MANIFEST, check_manifest, read_episodes, scenario_hash
from asv_safety.cli import main

from .conftest import CONFIGS, ROOT

ARGS = ["--mode", "mpc", "--t-max", "1.0", "--seed", "0", "--jobs", "1", "--no-progress"]
VARIABLE = {"solve_ms", "solve_ms_median", "solve_ms_p95", "solve_ms_max", "build_s"}


def _campaign(scenario, out, *extra):
    return main(["campaign", str(scenario), *ARGS, *extra, "--out", str(out)])


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished two-episode campaign (made once; each test works on a copy)."""
    out = tmp_path_factory.mktemp("campaign") / "done"
    assert _campaign(CONFIGS / "paper.toml", out, "--episodes", "2") == 0
    return out


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _variant(tmp_path, old, new):
    text = (CONFIGS / "paper.toml").read_text()
    assert old in text
    path = tmp_path / "paper.toml"  # same name: only the content differs
    path.write_text(text.replace(old, new, 1))
    return path


def test_the_manifest_records_what_the_episodes_depend_on(finished, paper):
    m = json.loads((finished / MANIFEST).read_text())
    assert m["scenario_sha256"] == scenario_hash(paper) and len(m["scenario_sha256"]) == 64
    assert {k: m[k] for k in ("mode", "family", "seed", "estimator", "flow_offset", "t_max")} == {
        "mode": "mpc", "family": "paper", "seed": 0, "estimator": True, "flow_offset": 0.0, "t_max": 1.0}
    assert m["version"]
    assert scenario_hash(paper.replace(name="other")) != scenario_hash(paper)


def test_a_setting_added_later_leaves_older_campaigns_resumable(paper):
    """``controller.method``, ``rti_iterations`` and ``filter.settle_time`` came after the first campaigns: at
    the values that behave as before, the hash is that of the scenario without them (what those campaigns'
    manifests hold); away from them, another scenario."""
    import dataclasses
    import hashlib

    from asv_safety.scenario import scenario_to_dict

    data = scenario_to_dict(paper)
    del data["controller"]["method"], data["controller"]["rti_iterations"], data["filter"]["settle_time"]
    before = hashlib.sha256(json.dumps(data, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    assert scenario_hash(paper) == before
    assert scenario_hash(paper.replace(filter=dataclasses.replace(paper.filter, settle_time=5.0))) != before
    for change in ({"method": "rti"}, {"method": "sqp"}, {"rti_iterations": 3}):
        assert scenario_hash(paper.replace(controller=dataclasses.replace(paper.controller, **change))) != before


@pytest.mark.parametrize("change", ["seed", "mode", "scenario content", "estimator", "flow offset", "t_max"])
def test_resume_with_a_different_setting_is_refused_and_changes_nothing(change, finished, tmp_path, capsys):
    out = tmp_path / "copy"
    shutil.copytree(finished, out)
    before = _snapshot(out)
    scenario, extra = CONFIGS / "paper.toml", []
    if change == "seed":
        extra = ["--seed", "1"]
    elif change == "mode":
        extra = ["--mode", "mpc-cbf"]
    elif change == "scenario content":
        scenario = _variant(tmp_path, "cruise_speed = 0.5", "cruise_speed = 0.45")
    elif change == "estimator":
        scenario = _variant(tmp_path, "enabled = true", "enabled = false")
    elif change == "flow offset":
        extra = ["--flow-offset", "0.2"]
    else:
        extra = ["--t-max", "2.0"]
    key = {"scenario content": "scenario_sha256", "flow offset": "flow_offset"}.get(change, change)
    assert _campaign(scenario, out, "--episodes", "3", *extra, "--resume") == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert f"resume refused: {out} was started with {key} = " in err and "nothing was changed" in err
    assert _snapshot(out) == before  # episodes.jsonl byte-identical, nothing added or removed


def test_resume_without_a_manifest_is_refused(finished, tmp_path, capsys):
    out = tmp_path / "old"
    shutil.copytree(finished, out)
    (out / MANIFEST).unlink()
    before = _snapshot(out)
    assert _campaign(CONFIGS / "paper.toml", out, "--episodes", "3", "--resume") == 2
    assert "holds episodes but no manifest.json" in capsys.readouterr().err
    assert _snapshot(out) == before


def test_a_matching_resume_only_appends(finished, tmp_path):
    out = tmp_path / "more"
    shutil.copytree(finished, out)
    old = (out / EPISODES).read_bytes()
    assert _campaign(CONFIGS / "paper.toml", out, "--episodes", "3", "--resume") == 0
    new = (out / EPISODES).read_bytes()
    assert new.startswith(old) and len(new) > len(old)
    assert sorted(r["episode"] for r in read_episodes(out / EPISODES)) == [0, 1, 2]
    # resuming a finished campaign adds nothing
    assert _campaign(CONFIGS / "paper.toml", out, "--episodes", "3", "--resume") == 0
    assert (out / EPISODES).read_bytes() == new


_KILLER = textwrap.dedent("""
    import os, signal, sys
    import asv_safety.campaign as campaign
    from asv_safety.cli import main

    real, count = campaign.append_line, [0]

    def append_then_die(fd, text):
        count[0] += 1
        if count[0] == 2:  # half of the second line reaches the disk, then SIGKILL
            data = (text + "\\n").encode()
            os.write(fd, data[: len(data) // 2])
            os.kill(os.getpid(), signal.SIGKILL)
        real(fd, text)

    campaign.append_line = append_then_die
    sys.exit(main(sys.argv[1:]))
""")


def test_sigkill_during_a_write_loses_no_finished_episode(finished, tmp_path):
    out = tmp_path / "killed"
    argv = ["campaign", str(CONFIGS / "paper.toml"), *ARGS, "--backend", "threading", "--episodes", "3",
            "--out", str(out)]
    proc = subprocess.run([sys.executable, "-c", _KILLER, *argv], capture_output=True, text=True, timeout=300,
                          cwd=ROOT)
    assert proc.returncode == -9, proc.stderr
    cut = (out / EPISODES).read_bytes()
    first, rest = cut.split(b"\n", 1)
    assert rest and not rest.endswith(b"\n")  # one whole line, then half a line
    assert [r["episode"] for r in read_episodes(out / EPISODES)] == [0]
    assert main([*argv, "--resume"]) == 0
    after = (out / EPISODES).read_bytes()
    assert after.startswith(cut + b"\n")  # nothing rewritten: the cut line is ended and left alone
    records = read_episodes(out / EPISODES)
    assert sorted(r["episode"] for r in records) == [0, 1, 2]
    # the episodes equal those of an uninterrupted campaign (timing aside)
    reference = {r["episode"]: r for r in read_episodes(finished / EPISODES)}
    for r in records:
        if r["episode"] in reference:
            assert {k: v for k, v in r.items() if k not in VARIABLE} == \
                {k: v for k, v in reference[r["episode"]].items() if k not in VARIABLE}


def test_read_episodes_skips_what_is_not_an_episode_record(tmp_path):
    path = tmp_path / EPISODES
    path.write_bytes(b'{"episode": 0, "safe": true}\n[1, 2]\n{"episode": "x"}\n\xff\xfe\n'
                     b'{"episode": 0, "safe": false}\n{"episode": 1, "sa')
    assert read_episodes(path) == [{"episode": 0, "safe": True}]


@pytest.mark.parametrize("extra, needle", [
    (["--episodes", "1000000000"], "--episodes must lie in [1, 100000]"),
    (["--jobs", "100000"], "--jobs must lie in [1, 1024]"),
    (["--flow-offset", "nan"], "flow_offset must be finite"),
    (["--t-max", "1e9"], "t_max / controller.dt"),
    (["--backend", "dask", "--scheduler", "nowhere:port"], "--scheduler 'nowhere:port': cannot connect"),
])
def test_bad_campaign_arguments_are_one_line(extra, needle, tmp_path, capsys):
    if "dask" in extra:
        pytest.importorskip("dask.distributed")
    code = main(["campaign", str(CONFIGS / "paper.toml"), "--mode", "mpc", "--no-progress", *extra,
                 "--out", str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, err
    assert not (tmp_path / "c" / EPISODES).exists() or not (tmp_path / "c" / EPISODES).read_bytes()


@pytest.mark.parametrize("key, value", [("family", "clusters"), ("version", "0.0.1"), ("mode", "filter")])
def test_check_manifest_refuses_a_family_version_or_mode_change(key, value, finished):
    held = json.loads((finished / MANIFEST).read_text())
    check_manifest(held, dict(held), "here")  # the same settings pass
    with pytest.raises(ConfigError, match=f"resume refused: here was started with {key} = "):
        check_manifest({**held, key: value}, held, "here")
    # a manifest written before families existed means the one family there was, as does its former name
    legacy = {k: v for k, v in held.items() if k != "family"}
    check_manifest(legacy, held, "here")
    check_manifest({**held, "family": "slots"}, held, "here")
    with pytest.raises(ConfigError, match="family = 'paper', not 'crossflow' \\(--family differs\\)"):
        check_manifest(legacy, {**held, "family": "crossflow"}, "here")


def test_the_manifest_version_is_the_package_version(paper, monkeypatch):
    """One source of truth: ``asv_safety.__version__``, not the metadata of whatever is installed."""
    import importlib.metadata

    import asv_safety
    from asv_safety.campaign import campaign_manifest

    monkeypatch.setattr(importlib.metadata, "version", lambda name: "9.9.9-installed-elsewhere")
    assert campaign_manifest(paper, "mpc", 0, 0.0, 1.0)["version"] == asv_safety.__version__


def _geojson_scenario(folder, top):
    (folder / "reach.geojson").write_text(json.dumps(
        {"type": "Polygon", "coordinates": [[[0, 0], [30, 0], [30, top], [0, top], [0, 0]]]}))
    (folder / "s.toml").write_text('name = "reach"\n[start]\npose = [1.0, 2.0, 0.0]\n[goal]\npose = [20.0, 2.0, 0.0]\n'
                                   '[waterway]\ngeojson = "reach.geojson"\n[flow]\nfield = "none"\nbound = 0.2\n')
    return folder / "s.toml"


def test_an_edited_geojson_file_is_another_scenario(tmp_path):
    from asv_safety import load_scenario

    path = _geojson_scenario(tmp_path, 5)
    before = scenario_hash(load_scenario(path))
    _geojson_scenario(tmp_path, 4.5)  # same path, other banks
    assert scenario_hash(load_scenario(path)) != before
    assert scenario_hash(load_scenario(path)) == scenario_hash(load_scenario(path))
