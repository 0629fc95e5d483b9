"""``msg-client``: stream a folder of images, a video file or a camera into a session."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any, Optional, Sequence

from . import __version__
from .client import DEFAULT_URL, Client
from .errors import ApiError, ConnectionLostError, MsgError
from .graph import pairs_lines
from .session import Session
from .sources import FolderSource, Source, open_source
from .types import ModelBoxes


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="msg-client", description=__doc__)
    p.add_argument("--version", action="version", version=f"msg-client {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--url", default=os.environ.get("MSG_URL", DEFAULT_URL), help="server (env MSG_URL)")
        sp.add_argument("--api-key", default=os.environ.get("MSG_API_KEY"), help="API key (env MSG_API_KEY)")
        sp.add_argument("--timeout", type=float, default=120.0, help="seconds per request")

    s = sub.add_parser(
        "stream",
        help="stream frames into a session",
        description="Streams SOURCE into a new session (or resumes one with --session), shows "
        "progress, and writes the graph at the end. SOURCE is a folder of images (sorted by "
        "name; frame ids: the file stems), a video file (PyAV; frame ids: timestamps in "
        "seconds) or camera:N.",
    )
    s.add_argument("source", metavar="SOURCE")
    common(s)
    who = s.add_mutually_exclusive_group()
    who.add_argument("--session", metavar="ID", help="resume this session: frames it has are skipped")
    who.add_argument("--new", action="store_true", help="a new session (the default)")
    s.add_argument("--fps", type=float, help="at most N frames per second (video, camera)")
    s.add_argument("--max-side", type=int, metavar="N", help="downscale so the longest side is at most N px")
    s.add_argument(
        "--format",
        choices=["png", "jpeg"],
        help="re-encode frames (default: files as they are, decoded video/camera frames as JPEG)",
    )
    s.add_argument("--quality", type=int, default=90, help="JPEG quality")
    s.add_argument("--model-boxes", action="store_true", help="boxes from the server's GroundingDINO")
    s.add_argument("--prompt", help="what the detector looks for ('chair . table .'; with --model-boxes)")
    s.add_argument("--box-threshold", type=float, help="detector box threshold (with --model-boxes)")
    s.add_argument("--text-threshold", type=float, help="detector text threshold (with --model-boxes)")
    s.add_argument("--pp-threshold", type=float, help="place-place threshold of a new session")
    s.add_argument("--object-threshold", type=float, help="object threshold of a new session")
    s.add_argument("--window", type=int, default=8, help="frames in flight at most")
    s.add_argument(
        "--strict-order",
        action="store_true",
        help="after a frame is refused for a full queue, keep one frame in flight (no frame "
        "overtakes a refused one again; slower while other clients fill the queue)",
    )
    s.add_argument(
        "--out", metavar="DIR", help="write node-link.json, graph.graphml, results.json, pairs.txt"
    )
    s.add_argument(
        "--rerun",
        nargs="?",
        const="",
        metavar="FILE.rrd",
        help="live view in rerun: a spawned viewer, or an .rrd file",
    )
    s.add_argument("--no-progress", action="store_true", help="no progress bar")

    e = sub.add_parser("export", help="write a session's graph")
    e.add_argument("session", metavar="ID")
    common(e)
    e.add_argument("--format", default="node-link", choices=["node-link", "results", "graphml", "pairs"])
    e.add_argument("--output", "-o", help="file (default: stdout)")

    ls = sub.add_parser("sessions", help="list sessions")
    common(ls)
    return p


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _resume_command(argv: Sequence[str], session_id: str) -> str:
    out: list[str] = []
    skip = False
    for a in argv:
        if skip:
            skip = False
            continue
        if a == "--new":
            continue
        if a == "--session":
            skip = True
            continue
        if a.startswith("--session="):
            continue
        out.append(a)
    return shlex.join(["msg-client", *out, "--session", session_id])


def write_outputs(session: Session, out: Path, names: dict[str, str]) -> None:
    """node-link.json, graph.graphml, results.json and pairs.txt (frames named by their
    image file where they came from files)."""
    out.mkdir(parents=True, exist_ok=True)
    session.export("node-link", path=out / "node-link.json")
    session.export("graphml", path=out / "graph.graphml")
    session.export("results", path=out / "results.json")
    data = json.loads((out / "node-link.json").read_text())
    lines = pairs_lines(data, names)
    (out / "pairs.txt").write_text("".join(f"{line}\n" for line in lines))


def cmd_stream(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from tqdm import tqdm

    source: Source = open_source(args.source, args.fps)
    if args.fps and isinstance(source, FolderSource):
        _log("note: --fps applies to videos and cameras; every image of the folder is sent")
    image_format = args.format or ("jpeg" if source.kind in ("video", "camera") else None)
    client = Client(args.url, args.api_key, timeout=args.timeout)
    stored: set[str] = set()
    objects: set[int] = set()
    if args.session:
        session = client.session(args.session)
        info = session.info()
        stored = set(session.frame_ids())
        objects = set(range(info.counts.objects))
        _log(f"resuming session {session.id}: {len(stored)} frames already stored are skipped")
    else:
        model_boxes = None
        if args.model_boxes:
            model_boxes = ModelBoxes(args.prompt, args.box_threshold, args.text_threshold)
        elif args.prompt or args.box_threshold or args.text_threshold:
            raise SystemExit("--prompt / --box-threshold / --text-threshold need --model-boxes")
        session = client.create_session(
            model_boxes=model_boxes, pp_threshold=args.pp_threshold, object_threshold=args.object_threshold
        )
        _log(f"session {session.id} (viewer: {session.view_url()})")

    names: dict[str, str] = {}
    if isinstance(source, FolderSource):
        names = {p.stem: p.name for p in source.files}
    total = source.total
    if total is not None and isinstance(source, FolderSource):
        total -= sum(1 for p in source.files if p.stem in stored)
    bar = tqdm(total=total, unit="frame", dynamic_ncols=True, disable=True if args.no_progress else None)
    skipped = 0

    def frames() -> Any:
        nonlocal skipped
        for f in source:
            if f.frame_id in stored:
                skipped += 1
                if bar.total is not None and not isinstance(source, FolderSource):
                    bar.total = max(bar.n, bar.total - 1)
                continue
            yield f

    view = None
    if args.rerun is not None:
        from .rerun_view import RerunView

        view = RerunView(session.id, args.rerun or None)
    stream = session.stream(
        frames(),
        window=args.window,
        image_format=image_format,
        quality=args.quality,
        max_side=args.max_side,
        strict_order=args.strict_order,
    )
    started = time.monotonic()
    acked = 0
    try:
        for ack in stream:
            acked += 1
            if ack.delta is not None:
                objects.update(ack.delta.objects_created)
            bar.update(1)
            bar.set_postfix(objects=len(objects), refresh=False)
            if view is not None:
                view.log_ack(ack)
    except KeyboardInterrupt:
        stream.close()
        source.close()
        bar.close()
        if view is not None:
            view.close()
        _log(
            f"\ninterrupted: {acked} frames acknowledged in this run, session {session.id}.\n"
            f"resume with:\n  {_resume_command(argv, session.id)}"
        )
        return 130
    except (ApiError, ConnectionLostError) as e:
        bar.close()
        if view is not None:
            view.close()
        _log(f"error: {e}\nsession {session.id}; resume with:\n  {_resume_command(argv, session.id)}")
        return 1
    finally:
        source.close()
    bar.close()
    elapsed = time.monotonic() - started
    st = stream.stats
    rate = acked / elapsed if elapsed > 0 else 0.0
    if view is not None:
        view.close()
    info = session.info()
    _log(
        f"session {session.id}: {acked} frames in {elapsed:.1f} s ({rate:.2f} frames/s); "
        f"graph {info.counts.places} places, {info.counts.place_edges} place edges, "
        f"{info.counts.objects} objects; skipped {skipped} stored, {st.overloaded} refused for a full "
        f"queue and re-sent, {st.reconnects} reconnects, {st.already_stored} found stored on re-send"
        + (f", {st.out_of_order} applied out of upload order" if st.out_of_order else "")
    )
    if args.out:
        write_outputs(session, Path(args.out), names)
        _log(f"wrote {args.out}/node-link.json, graph.graphml, results.json, pairs.txt")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    session = Client(args.url, args.api_key, timeout=args.timeout).session(args.session)
    if args.output:
        session.export(args.format, path=args.output)
        return 0
    data = session.export(args.format)
    sys.stdout.write(json.dumps(data) + "\n" if isinstance(data, dict) else str(data))
    return 0


def cmd_sessions(args: argparse.Namespace) -> int:
    listing = Client(args.url, args.api_key, timeout=args.timeout).list_sessions()
    for s in listing.sessions:
        c = s.counts
        print(f"{s.id}\t{c.places} places\t{c.objects} objects\t{s.config.box_source}")
    for u in listing.unreadable:
        print(f"{u.id}\tunreadable: {u.error}")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    try:
        if args.command == "stream":
            return cmd_stream(args, argv)
        if args.command == "export":
            return cmd_export(args)
        return cmd_sessions(args)
    except MsgError as e:
        _log(f"error: {e}")
        return 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
