"""A campaign's directory: its manifest and its append-only episode file.

``manifest.json`` is written once, atomically, when a campaign starts; it records what the
episodes depend on. ``episodes.jsonl`` only ever grows: one JSON line per finished episode,
written by one ``write`` on a file opened with ``O_APPEND`` and fsync'ed. A line cut by a kill
is ended with a newline before the next append and skipped when the file is read, so a
finished line is never rewritten or lost.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from ._files import atomic_write_text, irregular_kind, read_text_file
from ._version import __version__
from .errors import ConfigError
from .families import ALIASES, DEFAULT_FAMILY
from .scenario import Scenario, scenario_to_dict

__all__ = ["CAMPAIGN_FILES", "EPISODES", "FAMILY", "MANIFEST", "append_line", "campaign_manifest", "check_manifest",
           "open_for_append", "prepare", "read_episodes", "scenario_hash", "scenario_to_dict"]

EPISODES, MANIFEST = "episodes.jsonl", "manifest.json"
"""The files of a campaign directory (beside ``aggregate.json`` and ``aggregate.md``)."""
CAMPAIGN_FILES = (MANIFEST, EPISODES, "aggregate.json", "aggregate.md")
"""Every file a campaign reads or writes in its directory."""
FAMILY = DEFAULT_FAMILY
"""The family of a campaign that names none (``paper``: one obstacle per slot along the channel)."""
_MANIFEST_CHECKS = (("mode", "--mode"), ("family", "--family"), ("seed", "--seed"),
                    ("flow_offset", "--flow-offset"), ("t_max", "--t-max or simulation.t_max"),
                    ("estimator", "[estimator] enabled"), ("scenario_sha256", "the scenario's content"),
                    ("version", "the asv_safety version"))

# Settings added after campaigns of format 1 were first written, with the value that behaves as before
# they existed. At that value they are left out of the scenario's hash, so such a campaign still resumes.
_LATER_SETTINGS = (("controller", "method", "converged"), ("controller", "rti_iterations", 2),
                   ("filter", "settle_time", 0.0))


def read_episodes(path: str | Path) -> list[dict[str, Any]]:
    """Finished episodes of a campaign file, first record of each episode.

    A line that is not a JSON record of an episode (a line cut by a kill mid-write) is ignored.

    Raises
    ------
    ConfigError
        When ``path`` is a directory, a FIFO or a device (reading a FIFO would block).
    """
    p = Path(path)
    kind = irregular_kind(p)
    if kind is not None:
        raise ConfigError(f"cannot read campaign episodes {str(p)!r}: it is {kind}, not a regular file",
                          field="episodes")
    if not p.exists():
        return []
    out, seen = [], set()
    for line in p.read_bytes().split(b"\n"):
        try:
            rec = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            continue
        if isinstance(rec, dict) and isinstance(rec.get("episode"), int) and rec["episode"] not in seen:
            seen.add(rec["episode"])
            out.append(rec)
    return out


def scenario_hash(sc: Scenario) -> str:
    """SHA-256 of the resolved scenario (every value, defaults included), as canonical JSON.

    A setting added since campaigns were first written counts only away from the value that behaves as
    before it existed (``controller.method = "converged"``, ``controller.rti_iterations = 2``,
    ``filter.settle_time = 0``): a campaign begun before it resumes.

    A waterway read from a GeoJSON file counts with its rings, not only its path: an edited file
    is another scenario.
    """
    data = scenario_to_dict(sc)
    for table, key, before in _LATER_SETTINGS:
        if data.get(table, {}).get(key) == before:
            del data[table][key]
    if sc.waterway is not None and sc.waterway.geojson is not None:
        data["waterway"]["rings"] = [sc.waterway.exterior, *sc.waterway.interiors]
    text = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def campaign_manifest(base: Scenario, mode: str, seed: int, flow_offset: float, t_max: float | None,
                      family: str = FAMILY) -> dict[str, Any]:
    """What a campaign's episodes depend on: the content of ``manifest.json``."""
    return {"format": 1, "scenario": base.name, "scenario_sha256": scenario_hash(base), "mode": mode,
            "family": ALIASES.get(family, family), "seed": seed, "estimator": base.estimator.enabled,
            "flow_offset": flow_offset, "t_max": base.simulation.t_max if t_max is None else t_max,
            "version": __version__}


def check_manifest(held: dict[str, Any], wanted: dict[str, Any], where: str) -> None:
    """Refuse a resume whose settings differ from the manifest ``held`` (read from ``where``).

    Raises
    ------
    ConfigError
        Naming the first setting that differs, the campaign's value and the requested one.
    """
    for key, what in _MANIFEST_CHECKS:
        was = held.get(key)
        if key == "family":  # a manifest from before families existed, or with a family's former name
            was = ALIASES.get(was, was) if was is not None else FAMILY
        if was != wanted[key]:
            shown = (was, wanted[key]) if key != "scenario_sha256" else (str(was)[:12], wanted[key][:12])
            raise ConfigError(f"resume refused: {where} was started with {key} = {shown[0]!r}, not {shown[1]!r} "
                              f"({what} differs); nothing was changed, use the campaign's settings or another "
                              f"--out", field=key)


def _read_manifest(path: Path) -> dict[str, Any]:
    try:
        held = json.loads(read_text_file(path, "campaign manifest", 1 << 16))
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path} is not a campaign manifest: {exc}", field="manifest") from None
    if not isinstance(held, dict):
        raise ConfigError(f"{path} is not a campaign manifest", field="manifest")
    return held


def prepare(out: Path, wanted: dict[str, Any], resume: bool) -> list[dict[str, Any]]:
    """Check (resume) or write (new campaign) the manifest; the finished episodes."""
    path, manifest = out / EPISODES, out / MANIFEST
    held = path.exists() and path.stat().st_size > 0
    if held and not resume:
        raise ConfigError(f"{path} already holds episodes: use --resume, or another --out", field="out")
    if resume and manifest.exists():
        check_manifest(_read_manifest(manifest), wanted, str(out))
    elif held:
        raise ConfigError(f"resume refused: {out} holds episodes but no {MANIFEST} (an older campaign), so its "
                          f"settings cannot be checked; nothing was changed", field="manifest")
    else:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(manifest, json.dumps(wanted, indent=2) + "\n")
    done = read_episodes(path)
    for rec in done:
        family = rec.get("family", FAMILY)
        if (rec.get("mode") != wanted["mode"] or rec.get("campaign_seed") != wanted["seed"]
                or ALIASES.get(family, family) != wanted["family"]):
            raise ConfigError(f"{path}: episode {rec['episode']} was run with mode {rec.get('mode')!r}, seed "
                              f"{rec.get('campaign_seed')!r} and family {family!r}, not those of {MANIFEST}",
                              field="episodes")
    return done


def append_line(fd: int, text: str) -> None:
    """Append one line with one ``write`` (looped only if the kernel writes less), then fsync."""
    view = memoryview((text + "\n").encode("utf-8"))
    while view:
        view = view[os.write(fd, view):]
    os.fsync(fd)


def open_for_append(path: Path) -> int:
    """Open ``path`` for appending; a last line cut by a kill is ended first (it stays, ignored)."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    size = os.fstat(fd).st_size
    if size:
        with path.open("rb") as fh:
            fh.seek(size - 1)
            if fh.read(1) != b"\n":
                os.write(fd, b"\n")
                os.fsync(fd)
    return fd
