"""Stream a folder of images into a new session and print the scene graph.

python examples/stream_folder.py FOLDER [URL]
"""

import sys
from pathlib import Path

from msg_client import Client

folder = Path(sys.argv[1])
client = Client(sys.argv[2] if len(sys.argv) > 2 else "http://127.0.0.1:8080")
session = client.create_session()  # add model_boxes=True for the server's detector
images = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
for ack in session.stream(images, window=8):  # frame id = file stem; 8 frames in flight
    d = ack.delta
    if d is not None:
        print(f"{d.frame_id}: place {d.place_index}, {len(d.place_edges)} edges, new {d.objects_created}")

graph = session.graph()  # networkx
places = [n for n, a in graph.nodes(data=True) if a["type"] == "place"]
objects = [n for n, a in graph.nodes(data=True) if a["type"] == "object"]
print(f"session {session.id}: {len(places)} places, {len(objects)} objects, {graph.number_of_edges()} edges")
for node in objects:
    print(node, "seen in", [graph.nodes[p]["frame_id"] for p in graph.neighbors(node)])
