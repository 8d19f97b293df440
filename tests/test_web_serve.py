"""``catalog serve``: 127.0.0.1 only, bundle folders only; ``catalog publish`` through the CLI."""

from __future__ import annotations

import http.client
import json
import os
import re
import subprocess
import sys

import pytest
from click.testing import CliRunner

from catalog import bundle
from catalog.web_commands import list_bundles, resolve_request, serve_in_thread
from tests.test_web_helpers import make_asset, publish_via_catalog


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """published/oil (a bundle), a secret next to published/, and links that point out of it."""
    tmp_path = tmp_path_factory.mktemp("site")
    root = tmp_path / "home" / "published"
    bundle.write_bundle(make_asset(H=16, W=20, M=1), root / "oil", asset_id="oil", version=1, tile=16)
    secret = tmp_path / "home" / "secret.txt"
    secret.write_text("do not serve")
    (tmp_path / "home" / "catalog.sqlite").write_text("db")
    os.symlink(secret, root / "oil" / "link.txt")  # a link inside a bundle, pointing out
    os.symlink(root / "oil", root / "alias")  # a linked bundle folder
    os.symlink(tmp_path / "home", root / "oil" / "tiles" / "up")  # a linked folder on the way
    (root / ".oil.partial-1").mkdir()  # a staging folder
    (root / ".oil.partial-1" / "manifest.json").write_text((root / "oil" / "manifest.json").read_text())
    (root / "notabundle").mkdir()
    (root / "notabundle" / "index.html").write_text("x")
    server, base = serve_in_thread(root)
    host, port = server.server_address[:2]
    yield root, host, port
    server.shutdown()
    server.server_close()


def get(host, port, raw_path: str, method="GET"):
    c = http.client.HTTPConnection(host, port, timeout=10)
    # http.client sends the path exactly as given: no client-side normalisation of ../ or %2e
    c.putrequest(method, raw_path, skip_host=False, skip_accept_encoding=True)
    c.endheaders()
    r = c.getresponse()
    body = r.read()
    c.close()
    return r.status, dict(r.getheaders()), body


TRAVERSALS = [
    "/../secret.txt",
    "/oil/../../secret.txt",
    "/oil/../secret.txt",
    "/%2e%2e/secret.txt",
    "/%2E%2E/secret.txt",
    "/oil/%2e%2e/%2e%2e/secret.txt",
    "/oil/..%2f..%2fsecret.txt",
    "/oil/%2e%2e%2f%2e%2e%2fsecret.txt",
    "/oil/%252e%252e/%252e%252e/secret.txt",
    "/oil/..\\..\\secret.txt",
    "/oil/%5c..%5c..%5csecret.txt",
    "/oil/%00/../../secret.txt",
    "//etc/passwd",
    "/oil//etc/passwd",
    "/oil/%2fetc%2fpasswd",
    "/etc/passwd",
    "/" + "%2f".join(["", "etc", "passwd"]),
    "/oil/link.txt",
    "/alias/index.html",
    "/oil/tiles/up/secret.txt",
    "/oil/tiles/up/catalog.sqlite",
    "/.oil.partial-1/manifest.json",
    "/notabundle/index.html",
    "/oil/./manifest.json",
    "/oil/.",
    "/catalog.sqlite",
    "/oil/%ff%fe",
]


@pytest.mark.parametrize("path", TRAVERSALS)
def test_nothing_outside_the_bundle_folders_is_served(site, path):
    root, host, port = site
    status, _, body = get(host, port, path)
    assert status == 404, (path, status, body[:80])
    assert b"do not serve" not in body and b"root:" not in body


def test_absolute_form_request_target_is_confined_too(site):
    root, host, port = site
    status, _, body = get(host, port, f"http://{host}:{port}/../secret.txt")
    assert status == 404 and b"do not serve" not in body
    status, _, body = get(host, port, f"http://{host}:{port}/oil/manifest.json")
    assert status == 200 and json.loads(body)["id"] == "oil"


def test_bundle_files_index_and_redirect(site):
    root, host, port = site
    assert host == "127.0.0.1"
    status, headers, body = get(host, port, "/oil/index.html")
    assert status == 200 and headers["Content-Type"].startswith("text/html") and b"viewer.js" in body
    status, headers, body = get(host, port, "/oil/")
    assert status == 200 and b"manifest.js" in body
    status, headers, _ = get(host, port, "/oil")
    assert status == 301 and headers["Location"] == "/oil/"
    status, headers, body = get(host, port, "/oil/tiles/0/0_0.js")
    assert status == 200 and body.startswith(b'paintlightTile("0/0_0","data:image/png;base64,')
    assert headers["Content-Type"].startswith("text/javascript")
    status, headers, body = get(host, port, "/oil/manifest.json?x=1#frag")
    assert status == 200 and json.loads(body)["format"] == "paintlight-bundle"
    status, headers, body = get(host, port, "/oil/index.html", method="HEAD")
    assert status == 200 and body == b"" and int(headers["Content-Length"]) > 100
    status, _, _ = get(host, port, "/oil/index.html", method="POST")
    assert status == 501
    status, _, body = get(host, port, "/")
    assert status == 200
    # the index lists the real bundle only: not the alias link, the staging folder or the stray folder
    assert b'href="oil/"' in body and b"alias" not in body and b"partial" not in body
    assert b"notabundle" not in body


def test_list_bundles_and_resolve_request_directly(site):
    root, _, _ = site
    assert [m["_folder"] for m in list_bundles(root)] == ["oil"]
    assert resolve_request(root, "/oil/viewer.js")[0] == "file"
    assert resolve_request(root, "/oil/../oil/viewer.js") is None
    assert resolve_request(root, "relative/path") is None


def test_publish_and_serve_commands(tmp_path, monkeypatch):
    pytest.importorskip("catalog.api")
    from catalog.cli import main

    home = tmp_path / "home"
    asset = make_asset(H=20, W=24, M=2)
    runner = CliRunner()
    out = publish_via_catalog(home, asset, runner)
    man = bundle.read_manifest(out)
    assert man["id"] == "oil" and man["asset_version"] == 1 and (out / "index.html").is_file()
    assert man["metrics"]["fit_rms"] == 1.0
    # -o elsewhere; an occupied folder that is not a bundle is refused with exit 2
    other = tmp_path / "site"
    r = runner.invoke(main, ["publish", "oil", "--home", str(home), "-o", str(other), "--tile", "16"])
    assert r.exit_code == 0, r.output
    assert bundle.read_manifest(other)["tile"] == 16
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "thesis.txt").write_text("mine")
    r = runner.invoke(main, ["publish", "oil", "--home", str(home), "-o", str(busy)])
    assert r.exit_code == 2 and "not a paintlight bundle" in r.output
    assert (busy / "thesis.txt").read_text() == "mine"
    r = runner.invoke(main, ["publish", "nope", "--home", str(home)])
    assert r.exit_code == 2
    r = runner.invoke(main, ["publish", "oil", "--home", str(home), "--tile", "100"])
    assert r.exit_code == 2 and "power of two" in r.output
    # serve, as a real process: prints its URL, answers on 127.0.0.1, lists the bundle
    cmd = [sys.executable, "-m", "catalog.cli", "serve", "--port", "0", "--home", str(home)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        m = re.search(r"http://(127\.0\.0\.1):(\d+)/", line)
        assert m, line
        status, _, body = get(m.group(1), int(m.group(2)), "/")
        assert status == 200 and b'href="oil/"' in body
        status, _, body = get(m.group(1), int(m.group(2)), "/oil/manifest.json")
        assert status == 200 and json.loads(body)["id"] == "oil"
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        proc.stdout.close()
        proc.stderr.close()
    # serve refuses a home with nothing published
    r = runner.invoke(main, ["serve", "--home", str(tmp_path / "empty"), "--port", "0"])
    assert r.exit_code == 2 and "publish" in r.output
