"""Against a live server: the client's graph equals `msg-server infer` on the same frames
(the comparison tests/curl/graph_parity.sh makes), and every read route works."""

from __future__ import annotations

import threading
import xml.etree.ElementTree as ET
from typing import Any, Callable

import networkx as nx
import pytest

from msg_client import ApiError, Client, DeltaEvent, Frame, SessionNotFoundError

from conftest import Live, Server, compare_results

N = 60  # frames (of 335): the first N in the published order


def gt_frames(live: Live, n: int) -> list[Frame]:
    dets = live.gt_detections()
    return [Frame(f, live.image(f), dets[f]) for f in live.frame_ids(n)]


def test_graph_through_the_client_equals_infer(
    live: Live, shared_server: Server, infer_gt: Callable[[int], dict[str, Any]]
) -> None:
    run = live.run_json()
    client = Client(shared_server.url)
    session = client.create_session(
        box_source="ground_truth", pp_threshold=run["pp_threshold"], object_threshold=run["object_threshold"]
    )
    frames = gt_frames(live, N)

    # Follow the SSE feed from the start while uploading.
    live_events: list[DeltaEvent] = []
    follower = session.events(last_event_id=0, idle_timeout=30)

    def follow() -> None:
        for ev in follower:
            live_events.append(ev)
            if len(live_events) == N:
                return

    t = threading.Thread(target=follow, daemon=True)
    t.start()

    # The first 10 as multipart requests, the rest pipelined over the WebSocket.
    first = session.add_frames(frames[:10], batch_size=5)
    assert [a.frame_id for a in first] == live.frame_ids(10)
    stream = session.stream(frames[10:], window=6)
    acks = stream.run()
    assert [a.frame_id for a in acks] == live.frame_ids(N)[10:]
    assert all(a.delta is not None and not a.already_stored for a in acks)
    assert stream.stats.out_of_order == 0 and stream.stats.failed == 0

    ours = session.export("results", pp_sim=True)
    assert isinstance(ours, dict)
    flips = compare_results(ours, infer_gt(N), run["pp_threshold"])
    assert flips <= 2

    # networkx graph from node-link, and the other formats agree with it.
    g = session.graph()
    places = [n for n, d in g.nodes(data=True) if d["type"] == "place"]
    objects = [n for n, d in g.nodes(data=True) if d["type"] == "object"]
    assert len(places) == N
    info = session.info()
    assert info.counts.places == N and len(objects) == info.counts.objects
    pp = [(a, b) for a, b, d in g.edges(data=True) if d["type"] == "place-place"]
    assert len(pp) == info.counts.place_edges
    assert session.frame_ids() == live.frame_ids(N)
    graphml = session.export("graphml")
    assert isinstance(graphml, str)
    root = ET.fromstring(graphml)
    ns = {"g": "http://graphml.graphdrawing.org/xmlns"}
    assert len(root.findall(".//g:node", ns)) == g.number_of_nodes()
    assert len(root.findall(".//g:edge", ns)) == g.number_of_edges()
    pairs = session.export("pairs")
    assert isinstance(pairs, str) and len(pairs.splitlines()) == len(pp)
    assert isinstance(nx.node_link_data(g), dict)

    # SSE: the live follower saw every delta once, in order; a resume replays the rest.
    t.join(timeout=30)
    assert [e.id for e in live_events] == list(range(1, N + 1))
    assert [e.delta.frame_id for e in live_events] == live.frame_ids(N)
    resumed = [e.id for e in session.events(last_event_id=N - 5, idle_timeout=1.0)]
    assert resumed == list(range(N - 4, N + 1))

    # Localise a stored frame's own image with its boxes (a place vector depends on the
    # boxes): it is the best place, and each box matches the object it was assigned to.
    target = live.frame_ids(N)[17]
    target_boxes = live.gt_detections()[target]
    assert target_boxes
    loc = session.localize(live.image(target), target_boxes, k=3)
    assert loc.places[0].frame_id == target and loc.places[0].similarity > 0.999
    assert len(loc.places) == 3
    stored = next(a.delta for a in acks if a.frame_id == target)
    assert stored is not None
    assigned = {a.detection: a.object_id for a in stored.assignments}
    assert [(o.query, o.object_id, o.above_threshold) for o in loc.objects] == [
        (i, assigned[i], True) for i in range(len(target_boxes))
    ]
    sub = session.subgraph(frame=target, hops=1)
    assert target in sub.image_ids
    assert [p.frame_id for p in sub.places if p.hops == 0] == [target]
    assert session.subgraph_pairs(frame=target, hops=1).count("\n") == len(sub.place_edges)
    assert session.thumbnail(target).startswith(b"\xff\xd8")

    ids = [s.id for s in client.list_sessions().sessions]
    assert session.id in ids
    session.delete()
    with pytest.raises(SessionNotFoundError) as e:
        session.info()
    assert e.value.status == 404 and e.value.error_type == "session_not_found"


def test_image_kinds_give_the_same_graph(live: Live, shared_server: Server) -> None:
    """A path, PNG bytes, a PIL image and a numpy array of the same frame are one image."""
    import numpy as np
    from PIL import Image

    client = Client(shared_server.url)
    ids = live.frame_ids(4)
    paths = [live.image(f) for f in ids]
    sessions = []
    inputs: list[Callable[[Any], Any]] = [
        lambda p: p,
        lambda p: p.read_bytes(),
        lambda p: Image.open(p).convert("RGB"),
        lambda p: np.asarray(Image.open(p).convert("RGB")),
    ]
    for to_input in inputs:
        s = client.create_session()
        s.add_frames([(f, to_input(p)) for f, p in zip(ids, paths)])
        sessions.append(s)
    graphs = [s.export("results", pp_sim=True) for s in sessions]
    for g in graphs[1:]:
        assert isinstance(g, dict) and isinstance(graphs[0], dict)
        assert g["pp-sim"] == graphs[0]["pp-sim"]
    jpeg = client.create_session()
    acks = jpeg.add_frames([(f, p) for f, p in zip(ids, paths)], image_format="jpeg", quality=80)
    assert len(acks) == 4
    for s in [*sessions, jpeg]:
        s.delete()


def test_api_key_reaches_every_route(live: Live, start_server: Callable[..., Server]) -> None:
    server = start_server("--api-key", "s3cret", "--in-memory")
    anonymous = Client(server.url)
    assert anonymous.health()
    with pytest.raises(ApiError) as e:
        anonymous.list_sessions()
    assert e.value.status == 401 and e.value.error_type == "unauthorized"
    client = Client(server.url, api_key="s3cret")
    session = client.create_session()
    frames = [(f, live.image(f)) for f in live.frame_ids(3)]
    acks = session.stream(frames, window=2, transport="ws").run()  # the WebSocket handshake
    assert [a.frame_id for a in acks] == live.frame_ids(3)
    assert [e.id for e in session.events(last_event_id=0, idle_timeout=1.0)] == [1, 2, 3]
    assert session.frame_ids() == live.frame_ids(3)
    with pytest.raises(ApiError) as e:
        anonymous.session(session.id).stream(frames[:1], transport="ws").run()
    assert e.value.status == 401
