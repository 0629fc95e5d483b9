"""The server's node-link JSON (networkx ``node_link_data`` layout) as a networkx graph.

Nodes are ``place:<index>`` (attributes ``type="place"``, ``index``, ``frame_id``) and
``object:<id>`` (``type="object"``, ``object_id``, ``label``, ``uniq``, ``appearances``);
edges are ``place-place`` (``similarity``) and ``place-object`` (``bbox``, ``label``,
``score``)."""

from __future__ import annotations

from typing import Any

import networkx as nx


def from_node_link(data: dict[str, Any]) -> nx.Graph[Any]:
    """Builds the graph without :func:`networkx.node_link_graph`, whose keyword for the
    edge list changed between networkx versions."""
    g: nx.Graph[Any] = nx.MultiGraph() if data.get("multigraph") else nx.Graph()
    if data.get("directed"):
        g = nx.MultiDiGraph() if data.get("multigraph") else nx.DiGraph()
    g.graph.update(data.get("graph") or {})
    for node in data.get("nodes", []):
        attrs = {k: v for k, v in node.items() if k != "id"}
        g.add_node(node["id"], **attrs)
    for link in data.get("links", data.get("edges", [])):
        attrs = {k: v for k, v in link.items() if k not in ("source", "target")}
        g.add_edge(link["source"], link["target"], **attrs)
    return g


def place_frame_ids(data: dict[str, Any]) -> list[str]:
    """Frame ids of the place nodes, in place order."""
    places = [n for n in data.get("nodes", []) if n.get("type") == "place"]
    places.sort(key=lambda n: int(n.get("index", 0)))
    return [str(n["frame_id"]) for n in places]


def pairs_lines(data: dict[str, Any], names: dict[str, str]) -> list[str]:
    """hloc / COLMAP image pairs (``a b`` per place-place edge, earlier place first, as the
    server's ``format=pairs`` orders them), each frame named ``names[frame_id]`` when the
    frame came from a file, else by its frame id. White space and ``%`` in a name are
    percent-encoded so that one edge stays one two-token line."""
    frame_of: dict[str, str] = {}
    for n in data.get("nodes", []):
        if n.get("type") == "place":
            frame_of[str(n["id"])] = str(n["frame_id"])

    def token(frame_id: str) -> str:
        name = names.get(frame_id, frame_id)
        if not any(c.isspace() for c in name):
            return name
        return "".join(
            "".join(f"%{b:02X}" for b in c.encode()) if c.isspace() or c == "%" else c for c in name
        )

    out = []
    for link in data.get("links", []):
        if link.get("type") != "place-place":
            continue
        a, b = frame_of[str(link["source"])], frame_of[str(link["target"])]
        out.append(f"{token(a)} {token(b)}")
    return out
