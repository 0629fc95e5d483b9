"""Frame sources of the CLI: a folder of images, a video file (PyAV), a camera."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Iterator, Optional

from .frames import Frame

IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff"})
VIDEO_SUFFIXES = frozenset({".mp4", ".mkv", ".mov", ".avi", ".webm", ".m4v", ".mpg", ".mpeg", ".ts", ".nut"})


class Source:
    """An iterable of :class:`Frame`; ``total`` is the frame count when known, ``kind`` is
    ``folder``, ``video`` or ``camera``."""

    kind = "source"
    total: Optional[int] = None

    def __iter__(self) -> Iterator[Frame]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class FolderSource(Source):
    """Every image file of a folder (not recursive), sorted by name; frame id: the stem."""

    kind = "folder"

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.files = sorted(
            (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
            key=lambda p: p.name,
        )
        stems: dict[str, Path] = {}
        for p in self.files:
            if p.stem in stems:
                raise ValueError(f"{p.name} and {stems[p.stem].name} would both be frame {p.stem!r}")
            stems[p.stem] = p
        self.total = len(self.files)

    def __iter__(self) -> Iterator[Frame]:
        for p in self.files:
            yield Frame(p.stem, p, None, p.name)


def _timestamp_id(t: float, last: Optional[str]) -> str:
    fid = f"{t:.3f}"
    if fid == last:
        fid = f"{t:.6f}"
    return fid


class VideoSource(Source):
    """A video file decoded with PyAV; frame id: the frame's timestamp in seconds
    (``%.3f``, more digits where two frames would share one). ``fps`` keeps at most that
    many frames per second of video."""

    kind = "video"

    def __init__(self, path: Path, fps: Optional[float] = None) -> None:
        try:
            import av
        except ImportError as e:  # pragma: no cover - depends on the extra
            raise SystemExit("video sources need PyAV: pip install 'msg-client[video]'") from e
        self.path = path
        self.fps = fps
        self._av = av
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            n = int(s.frames or 0)
            if n and fps and s.average_rate:
                n = min(n, int(n * fps / float(s.average_rate)) + 1)
            self.total = n or None

    def __iter__(self) -> Iterator[Frame]:
        last: Optional[str] = None
        next_t: Optional[float] = None
        with self._av.open(str(self.path)) as c:
            stream = c.streams.video[0]
            stream.thread_type = "AUTO"
            for i, frame in enumerate(c.decode(stream)):
                t = frame.time
                if t is None:
                    rate = float(stream.average_rate or 30)
                    t = i / rate
                if self.fps:
                    if next_t is not None and t + 1e-9 < next_t:
                        continue
                    next_t = t + 1.0 / self.fps
                fid = _timestamp_id(float(t), last)
                last = fid
                yield Frame(fid, frame.to_ndarray(format="rgb24"))


class CameraSource(Source):
    """``camera:N``: frames of camera N (OpenCV when installed, else PyAV's v4l2 input on
    ``/dev/videoN``); frame id: the capture time (Unix seconds, ``%.3f``), so ids keep
    increasing across runs. ``fps`` caps the rate."""

    kind = "camera"

    def __init__(self, index: int, fps: Optional[float] = None) -> None:
        self.index = index
        self.fps = fps
        self._stop = False

    def close(self) -> None:
        self._stop = True

    def _frames_cv2(self) -> Optional[Iterator[Any]]:
        try:
            import cv2
        except ImportError:
            return None

        def gen() -> Iterator[Any]:
            cap = cv2.VideoCapture(self.index)
            if not cap.isOpened():
                raise SystemExit(f"cannot open camera {self.index}")
            try:
                while not self._stop:
                    ok, bgr = cap.read()
                    if not ok:
                        return
                    yield bgr[:, :, ::-1]
            finally:
                cap.release()

        return gen()

    def _frames_av(self) -> Iterator[Any]:
        try:
            import av
        except ImportError as e:
            raise SystemExit("camera sources need OpenCV or PyAV: pip install 'msg-client[camera]'") from e
        with av.open(f"/dev/video{self.index}", format="v4l2") as c:
            for frame in c.decode(video=0):
                if self._stop:
                    return
                yield frame.to_ndarray(format="rgb24")

    def __iter__(self) -> Iterator[Frame]:
        frames = self._frames_cv2() or self._frames_av()
        last: Optional[str] = None
        next_t = 0.0
        for rgb in frames:
            t = time.time()
            if self.fps:
                if t < next_t:
                    continue
                next_t = t + 1.0 / self.fps
            fid = _timestamp_id(t, last)
            last = fid
            yield Frame(fid, rgb)


def open_source(spec: str, fps: Optional[float] = None) -> Source:
    """A folder, a video file, or ``camera:N``."""
    if spec.startswith("camera:"):
        try:
            index = int(spec.split(":", 1)[1] or 0)
        except ValueError as e:
            raise SystemExit(f"bad camera {spec!r}: use camera:N") from e
        return CameraSource(index, fps)
    p = Path(spec)
    if p.is_dir():
        return FolderSource(p)
    if p.is_file():
        if p.suffix.lower() in IMAGE_SUFFIXES:
            raise SystemExit(f"{spec} is one image: give its folder")
        return VideoSource(p, fps)
    raise SystemExit(f"no such folder, video file or camera: {spec}")
