"""``catalog publish`` (write a static web viewer bundle) and ``catalog serve`` (show them locally).

Where bundles live
------------------
``catalog publish ID`` writes the bundle to ``$PAINTLIGHT_HOME/published/<ID>/`` unless ``-o DIR``
names another folder. ``catalog serve`` serves exactly the bundles under
``$PAINTLIGHT_HOME/published/`` (each folder holding a bundle ``manifest.json``), with an index page
at ``/`` and each bundle at ``/<ID>/``. A bundle written elsewhere with ``-o`` is a self-contained
folder to copy to any web server (or to open from disk: ``DIR/index.html``); ``serve`` shows it
only if it is inside ``published/``.

What ``serve`` refuses
----------------------
It binds to 127.0.0.1 only and answers GET and HEAD. It serves regular files inside a bundle
folder and nothing else: the request path is percent-decoded once, and any ``..`` or ``.``
segment, any segment starting with a dot (staging folders), a backslash or NUL byte, a path that
resolves (after following links) outside its bundle, or a symbolic link anywhere on the way, is
answered with 404, the same as a missing file (no hint of what exists outside).
"""

from __future__ import annotations

import html
import json
import os
import sys
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote, urlsplit

import click

from catalog.cliutil import home_option, resolve_home, version_option
from paintlight.errors import InputError

PUBLISHED = "published"
CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".json": "application/json",
    ".png": "image/png",
    ".webp": "image/webp",
    ".css": "text/css; charset=utf-8",
}


def published_dir(home) -> Path:
    """``<home>/published``: where ``publish`` writes by default and what ``serve`` serves."""
    return Path(resolve_home(home)) / PUBLISHED


@click.command("publish")
@click.argument("asset_id")
@version_option
@click.option("-o", "--output", "output", default=None, type=click.Path(file_okay=False, path_type=Path),
              help="Bundle folder (default: <home>/published/<ID>, which `catalog serve` serves).")
@click.option("--tile", default=512, show_default=True, type=int, help="Tile edge in pixels (power of two).")
@click.option("--precision", default="standard", show_default=True, type=click.Choice(["standard", "high"]),
              help="standard: diffuse colour in 8 bits (sRGB transfer), the rest in 16 (specular colour "
                   "on a log scale); high: diffuse colour in 16 bits too.")
@click.option("--silent", is_flag=True, help="Report no progress on standard error.")
@home_option
def publish(asset_id, version, output, tile, precision, silent, home):
    """Write a static web viewer bundle: relight the painting in any browser, no server needed.

    \b
    DIR/index.html   open it from disk or from any web server
    DIR/viewer.js    the WebGL 2 viewer (no third-party code)
    DIR/manifest.json, manifest.js, tiles/<level>/<row>_<col>.js
    """
    from catalog.api import Catalog
    from catalog.bundle import bundle_size, write_bundle
    from catalog.tiled import BandProgress

    home_path = resolve_home(home)
    with Catalog(home_path, create=False) as cat:
        n = cat.resolve_version(asset_id, version)
        asset = cat.open_asset(asset_id, n)  # maps read band by band, never whole
        record = cat.get(asset_id, n).to_dict()
    out = output if output is not None else home_path / PUBLISHED / asset_id
    with BandProgress(silent) as progress:
        man = write_bundle(asset, out, asset_id=asset_id, version=n, tile=tile, precision=precision,
                           record=record, progress=progress)
    n_tiles = sum(lv["rows"] * lv["cols"] for lv in man["levels"])
    size = bundle_size(out)
    click.echo(
        f"{out}: {asset_id} v{n}, {man['width']} x {man['height']} px, {len(man['levels'])} levels, "
        f"{n_tiles} tiles, {size / 1e6:.2f} MB; open {out / 'index.html'}"
    )


# ---------------------------------------------------------------------------------------------
# The server


def list_bundles(root: Path) -> list[dict]:
    """Manifests of the bundles directly under ``root`` (real folders only, no links), by id."""
    from catalog.bundle import BUNDLE_FORMAT

    out = []
    if not root.is_dir():
        return out
    for d in sorted(root.iterdir()):
        if d.name.startswith(".") or d.is_symlink() or not d.is_dir():
            continue
        try:
            m = json.loads((d / "manifest.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if isinstance(m, dict) and m.get("format") == BUNDLE_FORMAT:
            m["_folder"] = d.name
            out.append(m)
    return out


def index_page(bundles: list[dict]) -> bytes:
    rows = []
    for m in bundles:
        md = m.get("metadata") or {}
        folder = html.escape(m["_folder"], quote=True)
        rows.append(
            "<tr><td><a href=\"{f}/\">{title}</a></td><td>{id}</td><td>{v}</td><td>{who}</td>"
            "<td>{size}</td><td>{model}</td></tr>".format(
                f=folder,
                title=html.escape(str(m.get("title") or m.get("id"))),
                id=html.escape(str(m.get("id"))),
                v=html.escape(str(m.get("asset_version"))),
                who=html.escape(" ".join(str(x) for x in (md.get("artist"), md.get("year")) if x)),
                size=f"{m.get('width')} x {m.get('height')}",
                model=html.escape(str(m.get("model"))),
            )
        )
    empty = '<tr><td colspan="6">no bundles yet: run <code>catalog publish ID</code></td></tr>'
    body = "\n".join(rows) or empty
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><link rel="icon" href="data:,">
<title>paintlight: published assets</title>
<style>body{{font:14px system-ui,sans-serif;margin:2em;background:#1b1b1b;color:#ddd}}
a{{color:#9cf}}td,th{{padding:4px 12px;text-align:left}}th{{color:#999;font-weight:500}}</style></head>
<body><h1>Published assets</h1>
<table><tr><th>title</th><th>id</th><th>version</th><th>artist</th><th>pixels</th><th>model</th></tr>
{body}
</table></body></html>
"""
    return page.encode("utf-8")


def resolve_request(root: Path, raw_path: str):
    """Map a request path to what to serve, refusing anything outside the bundle folders.

    Returns
    -------
    ("index", None) | ("redirect", location) | ("file", Path) | None (404).
    """
    path = urlsplit(raw_path).path
    if not path.startswith("/"):
        return None
    decoded = unquote(path, errors="strict") if "%" in path else path
    if "\\" in decoded or "\x00" in decoded or "%" in decoded:
        return None
    segments = decoded.split("/")[1:]
    trailing = segments[-1] == "" if segments else True
    parts = [s for s in segments if s != ""]
    if len(parts) != len(segments) - (1 if trailing else 0):
        return None  # empty segments ("//") inside the path
    if any(s in (".", "..") or s.startswith(".") for s in parts):
        return None
    if not parts:
        return ("index", None)
    root_real = os.path.realpath(root)
    bundle = os.path.join(root_real, parts[0])
    if (os.path.islink(bundle) or not os.path.isdir(bundle)
            or not os.path.isfile(os.path.join(bundle, "manifest.json"))):
        return None
    if len(parts) == 1 and not trailing:
        return ("redirect", "/" + parts[0] + "/")
    rel = parts[1:] if len(parts) > 1 else []
    if trailing or not rel:
        rel = rel + ["index.html"]
    # no symbolic link anywhere between the bundle folder and the file
    p = bundle
    for s in rel:
        p = os.path.join(p, s)
        if os.path.islink(p):
            return None
    real = os.path.realpath(p)
    if os.path.commonpath([real, bundle]) != bundle or os.path.dirname(bundle) != root_real:
        return None
    if not os.path.isfile(real):
        return None
    return ("file", Path(real))


class BundleHandler(BaseHTTPRequestHandler):
    """GET/HEAD for the bundles under ``self.server.root`` (see :func:`resolve_request`)."""

    server_version = "paintlight-serve"
    sys_version = ""

    def log_message(self, fmt, *args):
        if getattr(self.server, "verbose", False):
            sys.stderr.write(f"{self.address_string()} - {fmt % args}\n")

    def _send(self, status, body: bytes, ctype: str, head: bool, extra=None):
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Cache-Control", "no-cache")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def _handle(self, head: bool):
        try:
            target = resolve_request(self.server.root, self.path)
        except (UnicodeDecodeError, ValueError):
            target = None
        if target is None:
            self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain; charset=utf-8", head)
        elif target[0] == "index":
            page = index_page(list_bundles(self.server.root))
            self._send(HTTPStatus.OK, page, "text/html; charset=utf-8", head)
        elif target[0] == "redirect":
            self._send(HTTPStatus.MOVED_PERMANENTLY, b"", "text/plain", head, {"Location": target[1]})
        else:
            p = target[1]
            try:
                body = p.read_bytes()
            except OSError:
                self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain; charset=utf-8", head)
                return
            ctype = CONTENT_TYPES.get(p.suffix.lower(), "application/octet-stream")
            self._send(HTTPStatus.OK, body, ctype, head)

    def do_GET(self):
        self._handle(head=False)

    def do_HEAD(self):
        self._handle(head=True)


def make_server(root, port: int = 8000, *, verbose: bool = False) -> ThreadingHTTPServer:
    """An HTTP server on 127.0.0.1:``port`` (0 = any free port) for the bundles under ``root``."""
    server = ThreadingHTTPServer(("127.0.0.1", int(port)), BundleHandler)
    server.root = Path(root)
    server.verbose = verbose
    server.daemon_threads = True
    return server


def serve_in_thread(root, port: int = 0):
    """Start :func:`make_server` in a daemon thread (tests); returns ``(server, base_url)``."""
    server = make_server(root, port)
    t = threading.Thread(target=server.serve_forever, name="paintlight-serve", daemon=True)
    t.start()
    host, p = server.server_address[:2]
    return server, f"http://{host}:{p}"


@click.command("serve")
@click.option("--port", default=8000, show_default=True, type=click.IntRange(0, 65535),
              help="TCP port on 127.0.0.1 (0 = any free port).")
@click.option("--verbose", is_flag=True, help="Log every request to standard error.")
@home_option
def serve(port, verbose, home):
    """Serve the published bundles (<home>/published/<ID>/) on 127.0.0.1 only, with an index page."""
    root = published_dir(home)
    if not root.is_dir():
        raise InputError("no published bundles here: run `catalog publish ID` first", path=str(root))
    try:
        server = make_server(root, port, verbose=verbose)
    except OSError as exc:
        raise InputError(f"cannot listen on 127.0.0.1:{port} ({exc.strerror})") from None
    host, p = server.server_address[:2]
    n = len(list_bundles(root))
    click.echo(f"serving {n} bundle(s) from {root} at http://{host}:{p}/  (Ctrl-C stops)")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
