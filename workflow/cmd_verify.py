"""``workflow verify [ID ...]``: check every chunk of every ingested capture store.

Each store under ``$PAINTLIGHT_HOME/captures/`` is checked against its sealed chunk list and the
crc32c of every chunk (:func:`catalog.integrity.verify_store`). A store that was never completed,
or whose chunks are damaged, truncated or missing, is reported chunk by chunk; the repair is to
re-ingest the capture (``workflow ingest`` rewrites a damaged store even when its input did not
change). Stores ingested before checksums existed are reported as unchecked. Exit status 1 when
anything is damaged.

``--json``: ``{"ok": bool, "captures": [{"id", "path", "status" ("ok" | "damaged" | "unchecked"),
"checksums", "chunks", "bytes", "problems": [{"array", "chunk", "key", "kind", "detail"}]}],
"summary": {"captures", "damaged", "unchecked", "chunks", "bytes", "seconds", "mb_per_s"}}``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import click

from catalog.cliutil import home_option, resolve_home
from catalog.verify import progress_option


def verify_captures(home, ids=(), progress: bool = False) -> dict:
    """Check the capture stores of ``home`` (the named ones, or all); the ``--json`` document."""
    from catalog import integrity
    from catalog.verify import Progress
    from workflow.capture import captures_dir, select_ids

    t0 = time.perf_counter()
    root = captures_dir(home)
    stores = {p.name[: -len(".zarr")]: p for p in sorted(root.glob("*.zarr"))} if root.is_dir() else {}
    keep = select_ids(list(stores), ids, noun="capture store", listed="stores", path=root)
    stores = {k: stores[k] for k in keep}
    bar = Progress(sum(integrity.store_size(p) for p in stores.values()), progress)
    out = []
    for cid, path in stores.items():
        report = integrity.verify_store(path, progress=bar)
        problems = [p.to_dict() for p in report.problems]
        attrs = {}
        try:
            attrs = json.loads((path / "zarr.json").read_text()).get("attributes", {})
        except (OSError, ValueError):
            pass  # reported by verify_store
        if (path / "zarr.json").exists() and attrs.get("complete") is not True:
            problems.append(
                {
                    "array": "",
                    "chunk": None,
                    "key": None,
                    "kind": "incomplete",
                    "detail": "the store was never completed",
                }
            )
        status = "damaged" if problems else ("ok" if report.checksummed else "unchecked")
        out.append(
            {
                "id": cid,
                "path": str(Path("captures") / path.name),
                "status": status,
                "checksums": report.checksummed,
                "chunks": report.chunks,
                "bytes": report.bytes_read,
                "problems": problems,
            }
        )
    bar.close()
    seconds = time.perf_counter() - t0
    nbytes = sum(c["bytes"] for c in out)
    damaged = sum(c["status"] == "damaged" for c in out)
    return {
        "ok": damaged == 0,
        "captures": out,
        "summary": {
            "captures": len(out),
            "damaged": damaged,
            "unchecked": sum(c["status"] == "unchecked" for c in out),
            "chunks": sum(c["chunks"] for c in out),
            "bytes": nbytes,
            "seconds": round(seconds, 4),
            "mb_per_s": round(nbytes / 1e6 / seconds, 1) if seconds > 0 else None,
        },
    }


@click.command("verify")
@click.argument("capture_ids", nargs=-1)
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@progress_option
@home_option
def verify(capture_ids, as_json, progress, home):
    """Check every chunk of every ingested capture store (or the named ones).

    \b
    Reports each damaged or missing chunk as capture, array and chunk; exit status 1 when anything
    is damaged, 0 when everything is whole. Repair: re-ingest the capture.
    """
    from catalog.verify import print_entry, print_summary

    report = verify_captures(resolve_home(home), capture_ids, progress=progress)
    if as_json:
        click.echo(json.dumps(report, indent=2))
    else:
        for c in report["captures"]:
            print_entry(f"capture {c['id']}", c, written="ingested", repair=" (re-ingest it to repair)")
        print_summary(report["summary"], report["summary"]["captures"], "capture(s)")
    if not report["ok"]:
        sys.exit(1)
