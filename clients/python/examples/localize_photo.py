"""Localise a new photo against a session: the most similar places (frames) and, for boxes
given on the command line, the objects they match.

    python examples/localize_photo.py SESSION_ID PHOTO [x1,y1,x2,y2 ...] [--url URL]
"""

import argparse

from msg_client import Client

p = argparse.ArgumentParser()
p.add_argument("session")
p.add_argument("photo")
p.add_argument("boxes", nargs="*", help="x1,y1,x2,y2 in the photo's pixels")
p.add_argument("--url", default="http://127.0.0.1:8080")
p.add_argument("-k", type=int, default=5)
args = p.parse_args()

session = Client(args.url).session(args.session)
boxes = [[float(v) for v in b.split(",")] for b in args.boxes]
result = session.localize(args.photo, detections=boxes, k=args.k)  # the session is not changed
for m in result.places:
    print(f"place {m.place_index} (frame {m.frame_id}): similarity {m.similarity:.3f}")
for o in result.objects:
    verdict = "matches" if o.above_threshold else "is closest to (below threshold)"
    print(f"box {o.query} {verdict} object {o.object_id} (similarity {o.similarity})")
if result.places:
    best = result.places[0].frame_id
    around = session.subgraph(frame=best, hops=1)
    print(f"images around frame {best} for a local reconstruction: {around.image_ids}")
