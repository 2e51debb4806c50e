"""Stores in S3-compatible object storage: the store commands on s3:// paths against a moto
S3 server on 127.0.0.1, compared with the same commands on a local store of the same build.

tests/run.sh sets STEREOCT_BIN (the release binary), STEREOCT_TEST_BUILD (a 3-layer
synthetic build) and STEREOCT_TEST_BUILD_STORE (that build ingested to a local store).
"""

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import time
import urllib.request
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import zarr

KEY, SECRET, BUCKET = "stereoct", "stereoct-secret", "builds"


def env_path(name: str) -> Path:
    value = os.environ.get(name)
    if not value:
        pytest.fail(f"{name} is not set (tests/run.sh sets it)")
    return Path(value)


@pytest.fixture(scope="module")
def binary() -> Path:
    return env_path("STEREOCT_BIN")


@pytest.fixture(scope="module")
def build() -> Path:
    return env_path("STEREOCT_TEST_BUILD")


@pytest.fixture(scope="module")
def local() -> Path:
    return env_path("STEREOCT_TEST_BUILD_STORE")


@pytest.fixture(scope="module")
def s3(s3_server):
    import boto3

    client = boto3.client("s3", endpoint_url=s3_server, region_name="us-east-1",
                          aws_access_key_id=KEY, aws_secret_access_key=SECRET)
    client.create_bucket(Bucket=BUCKET)
    env = dict(os.environ, AWS_ACCESS_KEY_ID=KEY, AWS_SECRET_ACCESS_KEY=SECRET,
               AWS_REGION="us-east-1", AWS_ENDPOINT_URL=s3_server, AWS_ALLOW_HTTP="true")
    return SimpleNamespace(client=client, env=env, endpoint=s3_server)


def run(binary, *args, env, code=0):
    r = subprocess.run([str(binary), *map(str, args)], env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == code, (args, r.returncode, r.stderr)
    return r


def objects(client, prefix: str) -> dict[str, bytes]:
    """Every object under `prefix/`, by its key relative to the prefix."""
    out = {}
    for page in client.get_paginator("list_objects_v2").paginate(Bucket=BUCKET,
                                                                 Prefix=prefix + "/"):
        for o in page.get("Contents", []):
            body = client.get_object(Bucket=BUCKET, Key=o["Key"])["Body"].read()
            out[o["Key"][len(prefix) + 1:]] = body
    return out


def files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes()
            for p in root.rglob("*") if p.is_file()}


def exists(client, key: str) -> bool:
    return client.list_objects_v2(Bucket=BUCKET, Prefix=key).get("KeyCount", 0) > 0


@pytest.fixture(scope="module")
def remote(binary, build, s3) -> str:
    url = f"s3://{BUCKET}/site-a/build.zarr"
    run(binary, "ingest", build, "--out", url, env=s3.env)
    return url


def test_ingest_writes_the_bytes_a_local_ingest_writes(remote, local, s3):
    got = objects(s3.client, "site-a/build.zarr")
    want = files(local)
    assert sorted(got) == sorted(want)
    for key, body in want.items():
        assert got[key] == body, key
    # The lock object beside the store is gone once the writer is done.
    assert not exists(s3.client, "site-a/.build.zarr.lock")


def test_readers_give_the_local_results(binary, remote, local, s3, tmp_path):
    info = json.loads(run(binary, "info", remote, "--json", env=s3.env).stdout)
    here = json.loads(run(binary, "info", local, "--json", env=s3.env).stdout)
    assert info["layers"] == here["layers"] == [1, 2, 3]
    stats = json.loads(run(binary, "stats", remote, "--json", env=s3.env).stdout)
    want = json.loads(run(binary, "stats", local, "--json", env=s3.env).stdout)
    assert stats["layers"] == want["layers"]
    r = run(binary, "verify", remote, env=s3.env)
    assert remote in r.stdout
    for fmt, name in (("nrrd", "v.nrrd"), ("vti", "v.vti")):
        a, b = tmp_path / f"s3-{name}", tmp_path / f"local-{name}"
        run(binary, "export", remote, "--format", fmt, "--out", a, env=s3.env)
        run(binary, "export", local, "--format", fmt, "--out", b, env=s3.env)
        # A VTI names its source store; apart from that, the same bytes.
        got = a.read_bytes().replace(remote.encode(), str(local).encode())
        assert got == b.read_bytes(), fmt
    a, b = tmp_path / "s3.png", tmp_path / "local.png"
    for store, out in ((remote, a), (local, b)):
        run(binary, "render", store, "--out", out, "--size", "160x120", "--backend", "cpu",
            env=s3.env)
    assert a.read_bytes() == b.read_bytes()
    for store, out in ((remote, tmp_path / "maps-s3"), (local, tmp_path / "maps-local")):
        run(binary, "maps", store, "--layer", "2", "--channel", "thickness", "--out", out,
            "--width", "400", env=s3.env)
    assert ((tmp_path / "maps-s3" / "layer-0002-thickness.png").read_bytes()
            == (tmp_path / "maps-local" / "layer-0002-thickness.png").read_bytes())
    report = tmp_path / "report"
    run(binary, "report", remote, "--out", report, "--backend", "cpu", env=s3.env)
    assert remote in (report / "index.html").read_text()


def test_zarr_python_reads_the_store_in_the_bucket(remote, local, s3):
    opts = {"key": KEY, "secret": SECRET, "client_kwargs": {"endpoint_url": s3.endpoint}}
    root = zarr.open_group(remote, mode="r", storage_options=opts)
    want = zarr.open_group(local, mode="r")
    assert root.attrs["stereoct"]["layers"] == [1, 2, 3]
    np.testing.assert_array_equal(root["thickness/1"][:], want["thickness/1"][:])
    np.testing.assert_array_equal(root["geometry/0"][:], want["geometry/0"][:])


def test_append_and_watch_build_the_same_store(binary, build, local, s3):
    url = f"s3://{BUCKET}/site-b/build.zarr"
    run(binary, "ingest", build, "--out", url, "--layers", "1..2", env=s3.env)
    assert json.loads(run(binary, "info", url, "--json", env=s3.env).stdout)["layers"] == [1, 2]
    run(binary, "ingest", build, "--out", url, "--append", "--layers", "3..3", env=s3.env)
    watched = f"s3://{BUCKET}/site-c/build.zarr"
    run(binary, "watch", build, "--store", watched, "--once", "--settle-ms", "0", env=s3.env)
    want = json.loads(run(binary, "stats", local, "--json", env=s3.env).stdout)["layers"]
    for store in (url, watched):
        got = json.loads(run(binary, "stats", store, "--json", env=s3.env).stdout)["layers"]
        assert got == want, store


def dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def host_name() -> str:
    return Path("/proc/sys/kernel/hostname").read_text().strip()


def test_the_lock_object_keeps_a_second_writer_out(binary, build, remote, s3):
    lock = "site-a/.build.zarr.lock"
    before = objects(s3.client, "site-a/build.zarr")
    holder = {"pid": 4242, "host": "press-7", "command": "watch", "since_unix_s": 1}
    s3.client.put_object(Bucket=BUCKET, Key=lock, Body=json.dumps(holder).encode())
    r = run(binary, "ingest", build, "--out", remote, "--append", "--layers", "3..3",
            env=s3.env, code=1)
    assert "press-7" in r.stderr and f"s3://{BUCKET}/{lock}" in r.stderr
    assert objects(s3.client, "site-a/build.zarr") == before
    # A holder of this host that no longer runs left it: taken over, and released after.
    holder.update(pid=dead_pid(), host=host_name())
    s3.client.put_object(Bucket=BUCKET, Key=lock, Body=json.dumps(holder).encode())
    r = run(binary, "ingest", build, "--out", remote, "--append", "--layers", "3..3",
            env=s3.env)
    assert "stale lock" in r.stderr
    assert not exists(s3.client, lock)
    assert objects(s3.client, "site-a/build.zarr") == before


def test_a_store_in_a_bucket_is_never_replaced(binary, build, remote, s3):
    before = objects(s3.client, "site-a/build.zarr")
    r = run(binary, "ingest", build, "--out", remote, "--force", env=s3.env, code=1)
    assert remote in r.stderr and "never replaced" in r.stderr
    assert objects(s3.client, "site-a/build.zarr") == before


def test_a_killed_ingest_leaves_no_store_and_is_replaced(binary, build, s3):
    url = f"s3://{BUCKET}/site-d/build.zarr"
    p = subprocess.Popen([str(binary), "ingest", str(build), "--out", url], env=s3.env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    # Killed once its first layer is written: the root, which makes it a store, is not.
    deadline = time.monotonic() + 120
    while not exists(s3.client, "site-d/build.zarr/records/1/zarr.json"):
        assert p.poll() is None and time.monotonic() < deadline, "ingest ended first"
        time.sleep(0.01)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not exists(s3.client, "site-d/build.zarr/zarr.json")
    r = run(binary, "info", url, env=s3.env, code=1)
    assert url in r.stderr and "unfinished" in r.stderr
    # The next ingest takes over the dead writer's lock and replaces the leftovers.
    r = run(binary, "ingest", build, "--out", url, env=s3.env)
    assert "stale lock" in r.stderr and "unfinished" in r.stderr
    assert json.loads(run(binary, "info", url, "--json", env=s3.env).stdout)["layers"] == [1, 2, 3]
    run(binary, "verify", url, env=s3.env)


def test_a_failed_ingest_leaves_nothing_in_the_bucket(binary, build, s3, tmp_path):
    broken = tmp_path / "build"
    shutil.copytree(build, broken)
    bad = broken / "layers" / "0003-fused.csv"
    bad.write_text(bad.read_text().replace(",", ";", 40))
    r = run(binary, "ingest", broken, "--out", f"s3://{BUCKET}/site-e/build.zarr",
            env=s3.env, code=1)
    assert "0003-fused.csv" in r.stderr
    assert not exists(s3.client, "site-e/")


def test_bad_urls_and_missing_stores_name_the_url(binary, build, s3):
    r = run(binary, "info", "s3:///build.zarr", env=s3.env, code=1)
    assert "no bucket" in r.stderr
    missing = f"s3://{BUCKET}/nowhere/build.zarr"
    r = run(binary, "info", missing, env=s3.env, code=1)
    assert missing in r.stderr and "no zarr.json" in r.stderr
    r = run(binary, "stats", "s3://no-such-bucket/build.zarr", env=s3.env, code=1)
    assert "s3://no-such-bucket/build.zarr" in r.stderr
    r = run(binary, "ingest", build, "--out", "s3://no-such-bucket/build.zarr", env=s3.env,
            code=1)
    # The listing's own reason, not a guess that something else is there.
    assert "s3://no-such-bucket" in r.stderr and "NoSuchBucket" in r.stderr, r.stderr
    assert "not a stereoct store" not in r.stderr, r.stderr
    r = run(binary, "upgrade", f"s3://{BUCKET}/site-a/build.zarr", env=s3.env, code=1)
    assert "local copy" in r.stderr
    plain = {k: v for k, v in s3.env.items() if k != "AWS_ALLOW_HTTP"}
    r = run(binary, "info", f"s3://{BUCKET}/site-a/build.zarr", env=plain, code=1)
    assert "AWS_ALLOW_HTTP=true" in r.stderr


def test_serve_renders_a_store_in_a_bucket(binary, remote, s3):
    p = subprocess.Popen([str(binary), "serve", remote, "--port", "0", "--backend", "cpu"],
                         env=s3.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        m = re.search(r"at (http://127\.0\.0\.1:\d+)/?", line)
        assert m, (line, p.poll())
        base = m.group(1)
        info = json.loads(urllib.request.urlopen(f"{base}/api/info", timeout=60).read())
        assert info["layers"] == [1, 2, 3]
        png = urllib.request.urlopen(f"{base}/api/render.png?size=96x64", timeout=120).read()
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
    finally:
        p.terminate()
        p.wait(timeout=30)
