"""Key frames from the three kinds of input: a video file, a folder of frames, a captions JSONL file.

Every source is sampled the same way (:func:`uniform_keyframes`): the first frame at or after each
multiple of ``interval_s`` from the first frame's time, as the paper samples one key frame per second.
Times are seconds from the start of the recording.
"""

from __future__ import annotations

import hashlib
import io
import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

from dygenc.data.episodes import iter_episode_records
from dygenc.errors import DataError

VIDEO_SUFFIXES = (".mp4", ".mkv", ".avi", ".mov", ".webm", ".m4v")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp")
FRAME_INDEX = "index.jsonl"  # optional in a frame folder: {"file": "...", "t": seconds} per line

T = TypeVar("T")


@dataclass(frozen=True)
class KeyFrame:
    """One key frame: its time in seconds, an id, and either a JPEG image or a caption.

    ``digest`` (SHA-256 of the JPEG bytes or of the caption) keys the response cache.
    """

    t: float
    frame_id: str
    image: bytes | None = None
    caption: str | None = None

    @property
    def digest(self) -> str:
        payload = self.image if self.image is not None else (self.caption or "").encode("utf-8")
        return hashlib.sha256(payload).hexdigest()


def uniform_keyframes(items: Iterable[tuple[float, T]], interval_s: float) -> Iterator[tuple[float, T]]:
    """Keeps the first item at or after each grid time t_first + k * interval_s (all when 0).

    ``items`` are (time, payload) pairs in increasing time; gaps longer than the interval skip the
    grid points that fall inside them, so a kept frame is never more than one per interval.
    """
    next_t: float | None = None
    for t, item in items:
        if next_t is None:
            next_t = t
        if interval_s <= 0 or t >= next_t - 1e-9:  # tolerance: 29.97 fps times are not exact multiples
            yield t, item
            if interval_s > 0:  # the first grid point after t
                next_t += (int((max(t, next_t) - next_t) // interval_s) + 1) * interval_s


def encode_jpeg(image, max_side: int) -> bytes:
    """A PIL image as JPEG bytes, shrunk so that its longer side is at most ``max_side`` pixels."""
    image = image.convert("RGB")
    if max_side and max(image.size) > max_side:
        scale = max_side / max(image.size)
        image = image.resize((max(1, round(image.width * scale)), max(1, round(image.height * scale))))
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=90)
    return buffer.getvalue()


def video_keyframes(path: Path, interval_s: float, max_side: int) -> list[KeyFrame]:
    """Decodes a video with PyAV (FFmpeg inside the wheel) and keeps one frame per interval."""
    import av

    def decoded() -> Iterator[tuple[float, object]]:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DataError(f"{path}: no video stream")
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            rate = float(stream.average_rate or 0) or None
            start: float | None = None
            for index, frame in enumerate(container.decode(stream)):
                t = frame.time if frame.time is not None else (index / rate if rate else None)
                if t is None:
                    raise DataError(f"{path}: frame {index} has no timestamp and the stream no frame rate")
                start = t if start is None else start
                yield t - start, frame

    try:
        frames = [
            KeyFrame(round(t, 6), f"{t:.3f}", image=encode_jpeg(frame.to_image(), max_side))
            for t, frame in uniform_keyframes(decoded(), interval_s)
        ]
    except av.error.FFmpegError as err:
        raise DataError(f"{path}: cannot decode video ({err})") from None
    if not frames:
        raise DataError(f"{path}: the video holds no frames")
    return frames


def _time_from_name(path: Path, frame_rate: float | None) -> float:
    numbers = re.findall(r"\d+(?:\.\d+)?", path.stem)
    if not numbers:
        raise DataError(
            f"{path}: no number in the file name to take the time from; name frames by their time or "
            f'frame number, or list them in {FRAME_INDEX} ({{"file": ..., "t": seconds}} per line)'
        )
    value = float(numbers[-1])
    return value / frame_rate if frame_rate else value


def frame_folder_keyframes(folder: Path, interval_s: float, max_side: int, frame_rate: float | None) -> list[KeyFrame]:
    """Image files of a folder. Times come from ``index.jsonl`` when present, else from the last
    number in each file name: seconds, or a frame number when ``frame_rate`` (frames/s) is given."""
    from PIL import Image, UnidentifiedImageError

    index_file = folder / FRAME_INDEX
    timed: list[tuple[float, Path]] = []
    if index_file.is_file():
        for obj, where in iter_episode_records(index_file):
            if not isinstance(obj, dict) or not isinstance(obj.get("file"), str):
                raise DataError(f"{where}: each line needs 'file' (a name in {folder}) and 't' (seconds)")
            timed.append((_number(obj, "t", where), folder / obj["file"]))
    else:
        timed = [(_time_from_name(p, frame_rate), p) for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES]
    if not timed:
        raise DataError(f"{folder}: no frames ({', '.join(IMAGE_SUFFIXES)} files)")
    timed.sort(key=lambda item: item[0])
    _check_increasing([t for t, _ in timed], lambda i: str(timed[i][1]))

    def load(path: Path) -> bytes:
        try:
            with Image.open(path) as image:
                return encode_jpeg(image, max_side)
        except (OSError, UnidentifiedImageError) as err:
            raise DataError(f"{path}: not a readable image ({err})") from None

    start = timed[0][0]
    return [
        KeyFrame(round(t - start, 6), path.name, image=load(path)) for t, path in uniform_keyframes(timed, interval_s)
    ]


def caption_keyframes(path: Path, interval_s: float) -> list[KeyFrame]:
    """A JSONL file of ``{"t": seconds, "caption": "..."}`` (optionally ``frame_id``) per key frame."""
    timed: list[tuple[float, tuple[str, str]]] = []
    for i, (obj, where) in enumerate(iter_episode_records(path)):
        if not isinstance(obj, dict):
            raise DataError(f"{where}: each line must be a JSON object with 't' and 'caption'")
        caption = obj.get("caption")
        if not isinstance(caption, str) or not caption.strip():
            raise DataError(f"{where}: field 'caption' must be a non-empty string, got {caption!r}")
        timed.append((_number(obj, "t", where), (str(obj.get("frame_id", i)), caption.strip())))
    _check_increasing([t for t, _ in timed], lambda i: f"{path}: caption {i}")
    return [
        KeyFrame(float(t), frame_id, caption=caption) for t, (frame_id, caption) in uniform_keyframes(timed, interval_s)
    ]


def _number(obj: dict, name: str, where: str) -> float:
    value = obj.get(name)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DataError(f"{where}: field {name!r} must be a number, got {value!r}")
    return float(value)


def _check_increasing(times: list[float], where: Callable[[int], str]) -> None:
    for i in range(1, len(times)):
        if times[i] <= times[i - 1]:
            raise DataError(f"{where(i)}: time {times[i]} does not increase (previous {times[i - 1]})")


def input_kind(path: Path) -> str:
    """``video``, ``frames`` or ``captions`` for an input path, or a :class:`DataError` saying why not."""
    if path.is_dir():
        return "frames"
    if not path.is_file():
        raise DataError(f"missing input {path}")
    if path.suffix.lower() in VIDEO_SUFFIXES:
        return "video"
    if path.suffix.lower() == ".jsonl":
        return "captions"
    raise DataError(
        f"{path}: not an input perceive reads: a video ({', '.join(VIDEO_SUFFIXES)}), a folder of frames, "
        "or a captions .jsonl file"
    )


def read_keyframes(path: Path, interval_s: float, max_side: int, frame_rate: float | None) -> list[KeyFrame]:
    """The key frames of any input kind (see :func:`input_kind`)."""
    kind = input_kind(path)
    if kind == "video":
        return video_keyframes(path, interval_s, max_side)
    if kind == "frames":
        return frame_folder_keyframes(path, interval_s, max_side, frame_rate)
    return caption_keyframes(path, interval_s)
