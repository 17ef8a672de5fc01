"""facecloud.batch: manifests, and whole runs on a real Dask LocalCluster of two worker processes.

The scans are small synthetic range scans (80 x 80 pixels, ~3k points) so that
a job takes about a second.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import tomli_w
from click.testing import CliRunner

from facecloud.batch import ManifestError, load_manifest, run, schema
from facecloud.batch.driver import LOCK, local_cluster
from facecloud.batch.manifest import JOB_KEYS, SHARED_KEYS, TOP_KEYS
from facecloud.config import Config
from facecloud.errors import FaceCloudError

distributed = pytest.importorskip("distributed", reason="needs facecloud[batch]")


@pytest.fixture(scope="module")
def scans(tmp_path_factory) -> Path:
    """Folder with s<k>_<i>.ply (subjects 0-5: neutral, smile; subject 0 also jaw_open)
    and bad.ply (not a PLY file)."""
    from facecloud.io import write
    from facecloud.synthetic import default_camera, scan_sequence

    folder = tmp_path_factory.mktemp("scans")
    camera = default_camera(80, 80, 560.0)
    for s in range(6):
        faces = ["neutral", "smile", "jaw_open"] if s == 0 else ["neutral", "smile"]
        clouds, _ = scan_sequence(faces, camera=camera, rng=s)
        for i, cloud in enumerate(clouds):
            write(cloud, folder / f"s{s}_{i}.ply")
    (folder / "bad.ply").write_text("ply\nthis is not a scan\n")
    return folder


@pytest.fixture(scope="module")
def client():
    with local_cluster(2) as cluster, distributed.Client(cluster) as c:  # as facecloud batch's
        yield c


def manifest(folder: Path, jobs: list[dict], defaults: dict | None = None, name="m.toml") -> Path:
    data = {"job": jobs} if defaults is None else {"defaults": defaults, "job": jobs}
    path = folder / name
    if path.suffix == ".json":
        path.write_text(json.dumps(data))
    else:
        path.write_text(tomli_w.dumps(data))
    return path


def pair(s: int, name: str | None = None, **extra) -> dict:
    return {"name": name or f"s{s}", "keyframes": [f"s{s}_0.ply", f"s{s}_1.ply"], **extra}


def snapshot(folder: Path) -> dict[str, tuple[int, bytes]]:
    """Every file under ``folder``: modification time (ns) and content."""
    return {
        str(p.relative_to(folder)): (p.stat().st_mtime_ns, p.read_bytes())
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def by_name(report) -> dict[str, dict]:
    return {j["name"]: j for j in report.jobs}


# -- the manifest -------------------------------------------------------------------------


def test_every_manifest_problem_is_reported_at_once_before_any_work(scans, tmp_path):
    out = tmp_path / "out"
    (out / "taken").mkdir(parents=True)  # not a job's folder: must not be replaced
    (out / "taken" / "precious.txt").write_text("mine")
    (out / "link").symlink_to(tmp_path)  # a job folder through a symlink leaves DIR
    before = snapshot(out)
    path = manifest(
        tmp_path,
        [
            {"name": "../x", "keyframes": [str(scans / "s0_0.ply"), str(scans / "s0_1.ply")]},
            {"name": "a/b", "keyframes": [str(scans / "s0_0.ply"), str(scans / "s0_1.ply")]},
            {"name": "ok", "keyframes": [str(scans / "s0_0.ply"), "nowhere.ply"], "colour": 1},
            {"name": "OK", "keyframes": [str(scans / "s1_0.ply"), str(scans / "s1_1.ply")]},
            {
                "name": "esc",
                "keyframes": [str(scans / "s1_0.ply"), str(scans / "s1_1.ply")],
                "render": ["../../evil.mp4", "/tmp/evil.gif"],
            },
            {
                "name": "cfg",
                "keyframes": [str(scans / "s1_0.ply"), str(scans / "s1_1.ply")],
                "frames": 3,
                "at": [0.5],
                "config": {"match": {"method": "magic", "nope": 1}, "colour": {}},
            },
            {"name": "taken", "keyframes": [str(scans / "s2_0.ply"), str(scans / "s2_1.ply")]},
            {"name": "link", "keyframes": [str(scans / "s2_0.ply"), str(scans / "s2_1.ply")]},
        ],
        defaults={"frames": 3, "sped": 2},
    )
    with pytest.raises(ManifestError) as info:
        run(path, out)  # no client: fails before a cluster is started
    problems = [(p.job, p.message) for p in info.value.problems]
    text = str(info.value)

    def has(job: str | None, *words: str) -> bool:
        return any(j == job and all(w in m for w in words) for j, m in problems)

    assert has("job '../x'", "not a plain folder name"), text
    assert has("job 'a/b'", "not a plain folder name"), text
    assert has("job 'ok'", "keyframe not found", "nowhere.ply"), text
    assert has("job 'ok'", "unknown key", "colour"), text
    assert has("job 'OK'", "only in case"), text
    assert has("job 'esc'", "'../../evil.mp4'", "outside"), text
    assert has("job 'esc'", "'/tmp/evil.gif'", "outside"), text
    assert has("job 'cfg'", "not both"), text
    assert has("job 'cfg'", "[match] method"), text
    assert has("job 'cfg'", "nope"), text
    assert has("job 'cfg'", "[colour]"), text
    assert has("job 'taken'", "not a batch job's folder"), text
    assert has("job 'link'", "symbolic link"), text
    assert has("[defaults]", "sped"), text
    assert len(problems) == 14, text
    assert text.count("\n") == len(problems)  # one line each, after the first
    assert snapshot(out) == before  # nothing written, nothing replaced
    assert sorted(p.name for p in out.iterdir()) == ["link", "taken"]


def test_cli_refuses_a_bad_manifest_with_exit_code_2(scans, tmp_path):
    path = manifest(
        scans, [pair(0, "../x"), pair(1, "fine", render=["../up.gif"])], name="bad.toml"
    )
    res = subprocess.run(
        [sys.executable, "-m", "facecloud", "batch", str(path), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2, res.stderr
    assert "2 problems in the manifest, nothing was run" in res.stderr
    assert "job '../x'" in res.stderr and "job 'fine': render '../up.gif'" in res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "out").exists()


def test_json_manifest_equals_toml_and_settings_merge_in_order(scans, tmp_path):
    marks = scans / "marks.json"
    marks.write_text('{"keyframes": [{}, {}]}')
    cfg = tmp_path / "cfg.toml"
    cfg.write_text("[morph]\nh = 1.0\nblank_spacings = 2.0\nframes = 7\n[match]\nk = 5\n")
    jobs = [
        pair(0, "a", config={"morph": {"h": 3.0}, "match": {"landmarks": "marks.json"}}),
        pair(1, "b", at=[0, 0.25, 1], seed=4, view=False),
    ]
    defaults = {"render": ["m.gif"], "view": True, "config": {"morph": {"h": 2, "stabilize": True}}}
    toml_m = load_manifest(manifest(scans, jobs, defaults), config=cfg)
    json_m = load_manifest(manifest(scans, jobs, defaults, name="m.json"), config=cfg)
    assert toml_m.jobs == json_m.jobs
    a, b = toml_m.jobs
    assert a.keyframes == (str(scans / "s0_0.ply"), str(scans / "s0_1.ply"))
    assert (a.frames, a.at, a.seed, a.render, a.view) == (7, None, 0, ("m.gif",), True)
    assert (b.frames, b.at, b.seed, b.render, b.view) == (
        None,
        (0.0, 0.25, 1.0),
        4,
        ("m.gif",),
        False,
    )
    # facecloud's defaults < -c CONFIG < [defaults].config < the job's config
    assert a.config["morph"]["h"] == 3.0 and b.config["morph"]["h"] == 2.0
    assert a.config["morph"]["stabilize"] is True and a.config["morph"]["blank_spacings"] == 2.0
    assert a.config["match"]["k"] == 5
    assert a.config["registration"] == Config().registration.__dict__
    assert a.config["match"]["landmarks"] == str(scans / "marks.json")  # the manifest's folder
    assert b.config["match"]["landmarks"] == ""


def test_the_shipped_schema_describes_the_model(scans):
    s = schema()
    assert set(s["properties"]) == set(TOP_KEYS)
    assert set(s["$defs"]["job"]["properties"]) == set(JOB_KEYS)
    assert set(s["$defs"]["shared"]["properties"]) == set(SHARED_KEYS)
    assert set(s["$defs"]["config"]["properties"]) == set(Config.__dataclass_fields__)
    jsonschema = pytest.importorskip("jsonschema")
    good = {"defaults": {"frames": 5}, "job": [pair(0), pair(1, at=[0, 1])]}
    jsonschema.validate(good, s)
    for bad in ({"job": [pair(0, "../x")]}, {"job": [pair(0, frames=3, at=[1])]}, {"job": []}):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, s)


def test_without_dask_the_error_names_the_extra(scans, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(FaceCloudError, match=r"facecloud\[batch\]"):
        run(manifest(scans, [pair(0)], {"frames": 2}), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_a_second_run_into_the_same_folder_is_refused(scans, tmp_path):
    fcntl = pytest.importorskip("fcntl")
    out = tmp_path / "out"
    out.mkdir()
    with open(out / LOCK, "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(FaceCloudError, match="another facecloud batch"):
            run(manifest(scans, [pair(0)], {"frames": 2}), out)
    assert sorted(p.name for p in out.iterdir()) == [LOCK]


# -- runs ---------------------------------------------------------------------------------


def test_a_bad_job_fails_alone_and_the_report_names_it(scans, tmp_path, client):
    jobs = [
        pair(0, "good0", view=True),
        {"name": "unreadable", "keyframes": ["bad.ply", "s1_1.ply"]},
        pair(1, "good1"),
        pair(2, "good2", render=["m.gif"]),
    ]
    small = {"render": {"width": 160, "height": 120}}
    path = manifest(scans, jobs, {"frames": 3, "config": small}, name="mixed.toml")
    out = tmp_path / "out"
    from facecloud.cli import app

    res = CliRunner().invoke(
        app,
        ["batch", str(path), "--out", str(out), "--scheduler", client.scheduler.address],
    )
    assert res.exit_code == 1, res.output
    report = json.loads((out / "report.json").read_text())
    status = {j["name"]: j["status"] for j in report["jobs"]}
    assert status == {"good0": "ok", "unreadable": "failed", "good1": "ok", "good2": "ok"}
    assert report["counts"] == {"ok": 3, "skipped": 0, "failed": 1, "not run": 0}
    bad = next(j for j in report["jobs"] if j["name"] == "unreadable")
    assert "bad.ply" in bad["error"] and "\n" not in bad["error"]
    assert "[" in res.output and "failed  unreadable: " in res.output  # plain log lines
    assert all(j["worker"].startswith("tcp://") and j["pid"] > 0 for j in report["jobs"])
    record = json.loads((out / "unreadable" / "job.json").read_text())
    assert record["status"] == "failed" and record["error"] == bad["error"]
    assert sorted(p.name for p in (out / "unreadable").iterdir()) == ["job.json"]
    for name in ("good0", "good1", "good2"):
        record = json.loads((out / name / "job.json").read_text())
        assert record["status"] == "ok"
        settings = json.loads(json.dumps(dataclasses.asdict(Config())))  # tuples as JSON arrays
        settings["render"].update(small["render"])
        assert record["config"] == settings
        assert [i["path"] for i in record["inputs"]] == record["keyframes"]
        assert all(len(i["sha256"]) == 64 for i in record["inputs"])
        assert {"read", "morph", "write", "total"} <= set(record["seconds"])
        assert sorted(p.name for p in (out / name).iterdir()) == sorted(
            [*record["files"], "job.json"]
        )
    assert "viewer.html" in os.listdir(out / "good0") and "m.gif" in os.listdir(out / "good2")
    assert not [p for p in out.iterdir() if p.name.startswith(".") and p.name != LOCK]


def test_a_failed_jobs_error_names_the_keyframes_file(scans, tmp_path, client):
    """The pipeline's "keyframe 1: ..." becomes the file's name in the report (here a
    keyframe in cm, which every command refuses)."""
    from facecloud.cli import app
    from facecloud.io import read, write

    write(read(scans / "s1_1.ply").scaled(0.1), tmp_path / "s1_1_cm.ply")
    job = {"name": "in_cm", "keyframes": [str(scans / "s1_0.ply"), "s1_1_cm.ply"]}
    path = manifest(tmp_path, [job], {"frames": 3})
    out = tmp_path / "out"
    res = CliRunner().invoke(
        app, ["batch", str(path), "--out", str(out), "--scheduler", client.scheduler.address]
    )
    assert res.exit_code == 1, res.output
    (record,) = json.loads((out / "report.json").read_text())["jobs"]
    assert record["status"] == "failed"
    assert record["error"].startswith(f"{tmp_path / 's1_1_cm.ply'}: looks like centimetres")


def test_a_rerun_does_no_work_and_redoes_only_what_changed(scans, tmp_path, client):
    jobs = [pair(3, "a"), pair(4, "b")]
    out = tmp_path / "out"
    first = run(manifest(tmp_path, _absolute(jobs, scans), {"frames": 3}), out, client)
    assert first.exit_code == 0 and first.counts["ok"] == 2
    files = {n: snapshot(out / n) for n in ("a", "b")}
    (out / ".tmp-a-0123456789ab").mkdir()  # left by an interrupted run
    again = run(manifest(tmp_path, _absolute(jobs, scans), {"frames": 3}), out, client)
    assert again.exit_code == 0 and again.counts["skipped"] == 2
    for name in ("a", "b"):
        assert snapshot(out / name) == files[name]  # not one file touched
        job = by_name(again)[name]
        assert set(job["seconds"]) == {"check", "total", "cpu"}  # nothing read, morphed, written
        assert job["seconds"]["total"] < by_name(first)[name]["seconds"]["morph"]
    assert not (out / ".tmp-a-0123456789ab").exists()
    # another seed for b, a frame of a deleted: both redone, nothing else
    (out / "a" / "frame_0001.ply").unlink()
    jobs[1]["seed"] = 1
    third = run(manifest(tmp_path, _absolute(jobs, scans), {"frames": 3}), out, client)
    assert {j["name"]: j["status"] for j in third.jobs} == {"a": "ok", "b": "ok"}
    assert json.loads((out / "b" / "job.json").read_text())["spec"]["seed"] == 1
    assert (out / "a" / "frame_0001.ply").read_bytes() == files["a"]["frame_0001.ply"][1]


def _absolute(jobs: list[dict], folder: Path) -> list[dict]:
    return [{**j, "keyframes": [str(folder / k) for k in j["keyframes"]]} for j in jobs]


def test_a_killed_worker_costs_only_its_job_and_the_run_completes(scans, tmp_path, client):
    names = [f"k{i}" for i in range(8)]
    jobs = [pair(i % 6, n) for i, n in enumerate(names)]
    path = manifest(scans, jobs, {"frames": 4}, name="kill.toml")
    out = tmp_path / "out"
    done: dict = {}
    runner = threading.Thread(target=lambda: done.update(report=run(path, out, client)))
    runner.start()
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # a job done and another one running
        done_folders = _finished(out)
        busy = [w for w, keys in client.processing().items() if keys]
        if done_folders and busy:
            break
        time.sleep(0.05)
    assert done_folders and busy, "no job finished, or none running, within 2 minutes"
    finished = {folder.name: snapshot(folder) for folder in done_folders}
    pids = client.run(os.getpid)
    os.kill(pids[busy[0]], signal.SIGKILL)
    runner.join(timeout=300)
    assert not runner.is_alive()
    report = done["report"]
    assert report.exit_code == 0, report.jobs
    assert set(by_name(report)) == set(names)
    assert all(j["status"] in ("ok", "skipped") for j in report.jobs)
    for name, files in finished.items():  # finished before the kill: untouched
        assert snapshot(out / name) == files
    for name in names:  # every folder complete
        record = json.loads((out / name / "job.json").read_text())
        assert record["status"] == "ok"
        assert all((out / name / f).is_file() for f in record["files"])
    assert not [p for p in out.iterdir() if p.name.startswith(".") and p.name != LOCK]
    client.wait_for_workers(2, timeout=120)  # the nanny restarted it


def _finished(out: Path) -> list[Path]:
    """The job folders in place (not the temporary ones)."""
    if not out.is_dir():
        return []
    return [p.parent for p in out.glob("*/job.json") if not p.parent.name.startswith(".")]


def test_batch_frames_are_byte_identical_to_facecloud_morph(scans, tmp_path, client):
    from facecloud.cli import app

    keyframes = [str(scans / f"s0_{i}.ply") for i in range(3)]
    cfg = tmp_path / "cfg.toml"
    cfg.write_text("[morph]\nstabilize = true\n[render]\nwidth = 160\nheight = 120\n")
    res = CliRunner().invoke(
        app,
        ["morph", *keyframes, "--frames", "5", "--seed", "3", "-c", str(cfg),
         "--out", str(tmp_path / "ref"), "--render", str(tmp_path / "ref.gif")],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    job = {"name": "same", "keyframes": keyframes, "frames": 5, "seed": 3, "render": ["m.gif"]}
    report = run(manifest(tmp_path, [job]), tmp_path / "out", client, config=cfg)
    assert report.exit_code == 0, report.jobs
    ref = sorted(p.name for p in (tmp_path / "ref").iterdir())
    assert ref == ["frame_0000.ply", "frame_0001.ply", "frame_0002.ply", "frame_0003.ply",
                   "frame_0004.ply", "frames.json", "motion.json", "opacity.npz",
                   "segments.npz"]  # fmt: skip
    for name in ref:
        assert (tmp_path / "out" / "same" / name).read_bytes() == (
            tmp_path / "ref" / name
        ).read_bytes(), name
    assert (tmp_path / "out" / "same" / "m.gif").read_bytes() == (tmp_path / "ref.gif").read_bytes()


def test_workers_run_numpy_on_one_thread(client):
    threadpoolctl = pytest.importorskip("threadpoolctl")
    from facecloud.batch.job import single_threaded

    def blas_threads() -> tuple[list[int], str | None, str | None]:
        import numpy  # noqa: F401  (loads its BLAS)
        import threadpoolctl

        threads = [p["num_threads"] for p in threadpoolctl.threadpool_info()]
        return (
            threads,
            os.environ.get("OPENBLAS_NUM_THREADS"),
            os.environ.get("MALLOC_TRIM_THRESHOLD_"),
        )

    for threads, blas, trim in client.run(blas_threads).values():
        assert threads and set(threads) == {1} and blas == "1"
        assert trim == os.environ.get("MALLOC_TRIM_THRESHOLD_")  # not dask's 65536 (unless ours)
    with single_threaded():
        assert {p["num_threads"] for p in threadpoolctl.threadpool_info()} == {1}
