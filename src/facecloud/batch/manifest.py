"""The batch manifest: a strict model of the jobs, with every problem reported at once.

A manifest is TOML (or the same structure as JSON)::

    [defaults]                      # optional; every key may also be given per job
    frames = 30                     # one of frames = N (>= 2, evenly over [0, K-1]) or
    # at = [0.0, 0.5, 1.0]          #   at = [t, ...] in [0, K-1] (K = keyframes of the job);
                                    #   neither: [morph] frames, as for `facecloud morph`
    render = ["morph.mp4"]          # animations in the job's folder (.gif or .mp4 file names)
    view = true                     # also the job's viewer.html
    seed = 0                        # as `facecloud morph --seed`
    [defaults.config.morph]         # overrides: the tables and keys of `facecloud dump-config --all`
    stabilize = true

    [[job]]
    name = "s01_smile"              # the output folder DIR/s01_smile/ (a plain folder name)
    keyframes = ["s01/neutral.ply", "s01/smile.ply"]   # relative to the manifest's folder
    [job.config.match]
    method = "paper"

The JSON Schema of this format is ``manifest.schema.json`` beside this module
(:func:`schema`); :func:`load_manifest` is the check that counts: it refuses
unknown keys at every level, and checks every value, the keyframes' existence,
that names are plain folder names, unique (also ignoring case) and that no
output falls outside the output folder or replaces a folder that is not a
batch job's. It collects every problem, then raises one :class:`ManifestError`
that lists them all, each with its job's name.

Settings of a job: facecloud's defaults < the ``-c CONFIG`` file <
``[defaults].config`` < the job's ``config``, merged key by key. A relative
``[match] landmarks`` file is relative to the manifest's folder (to the current
folder in a ``-c`` file, as for ``facecloud morph``).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import re
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from facecloud.config import Config, config_from_dict, load_config
from facecloud.errors import InputError

__all__ = [
    "Job",
    "Manifest",
    "ManifestError",
    "Problem",
    "config_from_dict",
    "load_manifest",
    "schema",
]

TOP_KEYS = ("defaults", "job")
SHARED_KEYS = ("frames", "at", "render", "view", "seed", "config")
JOB_KEYS = ("name", "keyframes", *SHARED_KEYS)
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
ANIMATION_SUFFIXES = (".gif", ".mp4")
VIEWER = "viewer.html"
JOB_FILE = "job.json"
REPORT = "report.json"
# files of a job's folder that a render output may not take
_OWN_FILE = re.compile(r"(frame_\d+\.ply|frames\.json|job\.json|viewer\.html)", re.IGNORECASE)


@dataclass(frozen=True)
class Problem:
    """One thing wrong with the manifest.

    Attributes
    ----------
    job : str or None
        The job's name (or ``job #i``), None for the file as a whole.
    message : str
        ``str(problem)`` is ``"<job>: <message>"`` (the message alone without a job).
    """

    job: str | None
    message: str

    def __str__(self) -> str:
        return self.message if self.job is None else f"{self.job}: {self.message}"


class ManifestError(InputError):
    """A manifest with problems (an :class:`~facecloud.errors.InputError`; the message has one
    line per problem, after the file's name).

    Parameters
    ----------
    path : path
        The manifest.
    problems : list of Problem

    Attributes
    ----------
    problems : list of Problem
        Every problem found.
    """

    def __init__(self, path: str | Path, problems: list[Problem]):
        self.problems = list(problems)
        n = len(self.problems)
        lines = [f"{n} problem{'s' if n != 1 else ''} in the manifest, nothing was run:"]
        lines += [f"  {p}" for p in self.problems]
        super().__init__("\n".join(lines), path)


@dataclass(frozen=True)
class Job:
    """One morph of a manifest, checked.

    Attributes
    ----------
    name : str
        Its folder's name in the output folder.
    keyframes : tuple of str
        Absolute paths, in order.
    frames : int or None
    at : tuple of float or None
        Exactly one is not None (N evenly spaced frames, or the frame times in
        ``[0, K - 1]``). A job's own frames / at replaces [defaults]'; neither anywhere: the
        settings' ``[morph] frames``, as for ``facecloud morph``.
    seed : int
        As ``facecloud morph --seed``.
    render : tuple of str
        Animation file names (.gif/.mp4) in the job's folder.
    view : bool
        Write ``viewer.html``.
    config : dict
        The job's effective settings (every key, as ``dataclasses.asdict(Config)``).
    """

    name: str
    keyframes: tuple[str, ...]
    frames: int | None
    at: tuple[float, ...] | None
    seed: int
    render: tuple[str, ...]
    view: bool
    config: dict[str, Any]

    def spec(self) -> dict[str, Any]:
        """The job as plain JSON-able data (a dict of its fields, lists for tuples, a copy of the
        settings): what a worker receives and job.json records.
        """
        return {
            "name": self.name,
            "keyframes": list(self.keyframes),
            "frames": self.frames,
            "at": None if self.at is None else list(self.at),
            "seed": self.seed,
            "render": list(self.render),
            "view": self.view,
            "config": copy.deepcopy(self.config),
        }


@dataclass(frozen=True)
class Manifest:
    """A checked manifest.

    Attributes
    ----------
    path : Path
        Its file.
    jobs : tuple of Job
        In file order.
    """

    path: Path
    jobs: tuple[Job, ...]


def schema() -> dict[str, Any]:
    """The manifest's JSON Schema (``manifest.schema.json``, shipped with the package), as a dict."""
    text = resources.files("facecloud.batch").joinpath("manifest.schema.json").read_text("utf-8")
    return json.loads(text)


def _base_config(config: Config | str | Path | dict[str, Any] | None) -> dict[str, Any]:
    if config is None or isinstance(config, str | Path):
        cfg = load_config(config)
    elif isinstance(config, dict):
        cfg = config_from_dict(config)
    else:
        cfg = config
    data = dataclasses.asdict(cfg)
    if data["match"]["landmarks"]:  # relative to where the command runs, as for facecloud morph
        data["match"]["landmarks"] = str(Path(data["match"]["landmarks"]).absolute())
    return data


def _read(path: Path) -> Any:
    suffix = path.suffix.lower()
    if suffix not in (".toml", ".json"):
        raise InputError(
            f"a manifest is .toml or .json, got {path.suffix or '(no suffix)'!r}", path
        )
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("manifest not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the manifest: {exc}", path) from None
    try:
        return tomllib.loads(text) if suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"not valid {suffix[1:].upper()}: {exc}", path) from None


class _Checker:
    """Collects problems while reading the tables of one manifest."""

    def __init__(self, folder: Path, out: Path | None):
        self.folder = folder
        self.out = out
        self.problems: list[Problem] = []

    def bad(self, who: str | None, message: str) -> None:
        self.problems.append(Problem(who, message))

    def keys(self, who: str | None, table: dict[str, Any], allowed: tuple[str, ...]) -> None:
        unknown = sorted(set(table) - set(allowed))
        if unknown:
            self.bad(who, f"unknown key(s) {', '.join(unknown)} (allowed: {', '.join(allowed)})")

    def shared(self, who: str, table: dict[str, Any]) -> dict[str, Any]:
        """The checked values of the keys a job and [defaults] share (only those given)."""
        got: dict[str, Any] = {}
        if "frames" in table and "at" in table:
            self.bad(who, "give one of frames = N or at = [t, ...], not both")
        if "frames" in table:
            n = table["frames"]
            if type(n) is not int or n < 2:
                self.bad(who, f"frames must be an integer >= 2, got {n!r}")
            got["frames"] = n
        if "at" in table:
            at = table["at"]
            ok = isinstance(at, list) and at and all(_number(t) for t in at)
            if not ok:
                self.bad(who, f"at must be a non-empty list of numbers, got {at!r}")
            got["at"] = tuple(float(t) for t in at) if ok else None
        if "render" in table:
            got["render"] = self.render(who, table["render"])
        if "view" in table:
            if type(table["view"]) is not bool:
                self.bad(who, f"view must be true or false, got {table['view']!r}")
            got["view"] = table["view"] is True
        if "seed" in table:
            seed = table["seed"]
            if type(seed) is not int or seed < 0:
                self.bad(who, f"seed must be an integer >= 0, got {seed!r}")
            got["seed"] = seed
        if "config" in table:
            got["config"] = self.config(who, table["config"])
        return got

    def render(self, who: str, value: Any) -> tuple[str, ...]:
        if not (isinstance(value, list) and all(isinstance(r, str) for r in value)):
            self.bad(who, f"render must be a list of file names, got {value!r}")
            return ()
        for r in value:
            if r != Path(r).name or r in ("", ".", "..") or "\\" in r:
                self.bad(
                    who,
                    f"render {r!r} would be written outside the job's folder: give a plain file name",
                )
            elif Path(r).suffix.lower() not in ANIMATION_SUFFIXES:
                self.bad(who, f"render {r!r}: an animation is .gif or .mp4")
            elif _OWN_FILE.fullmatch(r):
                self.bad(who, f"render {r!r} would replace one of the job's own files")
        if len({r.lower() for r in value}) != len(value):
            self.bad(who, f"render lists a file twice: {value!r}")
        return tuple(value)

    def config(self, who: str, value: Any) -> dict[str, Any]:
        """The checked overrides, every bad table or key reported (a relative landmarks
        file made absolute against the manifest's folder)."""
        if not isinstance(value, dict):
            self.bad(who, f"config must be a table of settings, got {value!r}")
            return {}
        tables = {f.name: f.type for f in dataclasses.fields(Config)}
        good: dict[str, Any] = {}
        for table, keys in value.items():
            if table not in tables:
                self.bad(who, f"config: unknown table [{table}] (tables: {', '.join(tables)})")
                continue
            if not isinstance(keys, dict):
                self.bad(who, f"config: [{table}] must be a table, got {keys!r}")
                continue
            for key, v in keys.items():
                try:
                    config_from_dict({table: {key: v}})
                except InputError as exc:
                    self.bad(who, f"config: {exc}")
                    continue
                good.setdefault(table, {})[key] = v
        marks = good.get("match", {}).get("landmarks")
        if marks:
            good["match"]["landmarks"] = str(self.folder / marks)
        return good

    def name(self, i: int, job: dict[str, Any], seen: dict[str, str]) -> str:
        """The job's name for messages; its problems recorded."""
        name = job.get("name")
        if not isinstance(name, str):
            who = f"job #{i + 1}"
            self.bad(
                who,
                'needs name = "..." (a plain folder name)'
                if name is None
                else f"name must be a string, got {name!r}",
            )
            return who
        who = f"job {name!r}"
        if not NAME.fullmatch(name):
            self.bad(
                who,
                "the name is not a plain folder name (letters, digits, '.', '_', '-', up to 128, "
                "starting with a letter or digit; no '/', no '..'): its output would not be a "
                "folder directly in the output folder",
            )
        elif name.lower() == REPORT:
            self.bad(who, f"the name {REPORT!r} is taken by the run's report")
        key = name.lower()
        if key in seen:
            self.bad(
                who,
                "an earlier job has this name (names must be unique)"
                if seen[key] == name
                else f"differs from the earlier job {seen[key]!r} only in case (names must be "
                "unique ignoring case: they are folders)",
            )
        else:
            seen[key] = name
        return who

    def keyframes(self, who: str, value: Any) -> tuple[str, ...]:
        if not (isinstance(value, list) and all(isinstance(k, str) and k for k in value)):
            self.bad(who, f"keyframes must be a list of file paths, got {value!r}")
            return ()
        if len(value) < 2:
            self.bad(who, f"keyframes: a morph needs at least 2, got {len(value)}")
        paths = []
        for k in value:
            p = (self.folder / k).absolute()
            if not p.exists():
                self.bad(who, f"keyframe not found: {p}")
            elif not p.is_file():
                self.bad(who, f"keyframe is not a file: {p}")
            paths.append(str(p))
        return tuple(paths)

    def output(self, who: str, name: str, keyframes: tuple[str, ...], marks: str) -> None:
        """The job's folder DIR/<name> must stay inside DIR and may only replace a job's folder."""
        if self.out is None or not NAME.fullmatch(name):
            return
        folder = self.out / name
        root = self.out.resolve()
        if folder.is_symlink():
            self.bad(
                who, f"{folder} is a symbolic link: the job's output would not stay in {self.out}"
            )
        elif folder.exists() and folder.resolve().parent != root:
            self.bad(who, f"{folder} leads outside {self.out}")
        elif folder.exists() and not (folder.is_dir() and (folder / JOB_FILE).is_file()):
            self.bad(
                who,
                f"{folder} exists and is not a batch job's folder (no {JOB_FILE}): "
                "it would be replaced; move it or choose another name or --out",
            )
        inside = [k for k in (*keyframes, marks) if k and _within(Path(k), folder)]
        for k in inside:
            self.bad(who, f"input {k} lies in the job's output folder, which the job replaces")


def _number(t: Any) -> bool:
    return isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t)


def _within(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
    except ValueError:
        return False
    return True


def _merge(base: dict[str, Any], *layers: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for layer in layers:
        for table, keys in layer.items():
            out[table].update(keys)
    return out


def load_manifest(
    path: str | Path,
    out: str | Path | None = None,
    config: Config | str | Path | dict[str, Any] | None = None,
) -> Manifest:
    """Read and check the manifest at ``path``.

    Parameters
    ----------
    path : path
        ``.toml`` or ``.json``, the format in the module docstring.
    out : path, optional
        The output folder the jobs will write to (``DIR/<name>/``); when given, the jobs'
        folders are checked against it too.
    config : Config, path or dict, optional
        The settings under the manifest's (a :class:`Config`, a TOML file as for ``-c``, or
        nested tables); default facecloud's defaults.

    Returns
    -------
    Manifest

    Raises
    ------
    ManifestError
        Listing every problem found, each with its job's name.
    InputError
        A file that cannot be read or parsed, or a bad ``config``.
    """
    path = Path(path)
    data = _read(path)
    base = _base_config(config)
    check = _Checker(path.absolute().parent, None if out is None else Path(out))
    if not isinstance(data, dict):
        raise ManifestError(path, [Problem(None, "the manifest must be a table (JSON object)")])
    check.keys(None, data, TOP_KEYS)
    if check.out is not None and check.out.exists() and not check.out.is_dir():
        check.bad(None, f"the output folder {check.out} exists and is not a folder")
    defaults_table = data.get("defaults", {})
    if not isinstance(defaults_table, dict):
        check.bad("[defaults]", "must be a table")
        defaults_table = {}
    check.keys("[defaults]", defaults_table, SHARED_KEYS)
    defaults = check.shared("[defaults]", defaults_table)
    tables = data.get("job")
    if not (isinstance(tables, list) and tables):
        check.bad(None, 'no jobs: give one or more [[job]] tables (a JSON list "job")')
        tables = []
    jobs, seen = [], {}
    for i, table in enumerate(tables):
        if not isinstance(table, dict):
            check.bad(f"job #{i + 1}", "must be a table")
            continue
        job = _job(check, i, table, defaults, base, seen)
        if job is not None:
            jobs.append(job)
    if check.problems:
        raise ManifestError(path, check.problems)
    return Manifest(path.absolute(), tuple(jobs))


def _job(
    check: _Checker,
    i: int,
    table: dict[str, Any],
    defaults: dict[str, Any],
    base: dict[str, Any],
    seen: dict[str, str],
) -> Job | None:
    """One [[job]] table checked against [defaults]; None when it has problems."""
    before = len(check.problems)
    who = check.name(i, table, seen)
    check.keys(who, table, JOB_KEYS)
    keyframes = check.keyframes(who, table.get("keyframes"))
    own = check.shared(who, table)
    spec = own if ("frames" in own or "at" in own) else defaults
    frames, at = spec.get("frames"), spec.get("at")
    if at and len(keyframes) >= 2 and not all(0 <= t <= len(keyframes) - 1 for t in at):
        check.bad(
            who,
            f"at: frame times must lie in [0, {len(keyframes) - 1}] for "
            f"{len(keyframes)} keyframes, got {list(at)}",
        )
    merged = _merge(base, defaults.get("config", {}), own.get("config", {}))
    marks = merged["match"]["landmarks"]
    if marks and not Path(marks).is_file():
        check.bad(who, f"config: [match] landmarks file not found: {marks}")
    name = table.get("name")
    if isinstance(name, str):
        check.output(who, name, keyframes, marks)
    if len(check.problems) > before:
        return None
    # types normalised (int -> float, ...), arrays as lists: the form job.json records
    merged = json.loads(json.dumps(dataclasses.asdict(config_from_dict(merged))))
    if frames is None and at is None:  # as facecloud morph without --frames / --at
        frames = merged["morph"]["frames"]
    return Job(
        name=name,
        keyframes=keyframes,
        frames=frames if at is None else None,
        at=at,
        seed=own.get("seed", defaults.get("seed", 0)),
        render=own.get("render", defaults.get("render", ())),
        view=own.get("view", defaults.get("view", False)),
        config=merged,
    )
