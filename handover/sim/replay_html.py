"""Reading a saved Meshcat replay back: the commands and the recording of a
`Meshcat.StaticHtml()` page.

The page inlines each command as base64 msgpack (`data:application/octet-binary`
URLs); `static_html_commands` decodes them in order, `recorded_tracks` collects
the set_animation command's tracks (what `meshcat.PublishRecording()` sent), so a
test can check what the saved replay shows at a given time: the geometry that
MeshcatVisualizer recorded and the `ReplayOverlays` (handover.sim.overlays).

The decoder is a small msgpack reader of the subset Meshcat writes, so reading a
page needs no msgpack package.
"""

import base64
import dataclasses
import math
import re
import struct
from typing import Any, NamedTuple


class MsgpackExt(NamedTuple):
    """A msgpack extension value (three.js typed arrays in Meshcat's set_object)."""

    code: int
    data: bytes


def _unpack(buf: bytes, i: int) -> tuple[Any, int]:
    """One msgpack value from buf[i:]; returns (value, next index)."""
    b = buf[i]
    i += 1
    if b <= 0x7F:
        return b, i
    if b >= 0xE0:
        return b - 0x100, i
    if 0x80 <= b <= 0x8F:
        return _unpack_map(buf, i, b & 0x0F)
    if 0x90 <= b <= 0x9F:
        return _unpack_array(buf, i, b & 0x0F)
    if 0xA0 <= b <= 0xBF:
        n = b & 0x1F
        return buf[i:i + n].decode("utf-8"), i + n
    if b == 0xC0:
        return None, i
    if b in (0xC2, 0xC3):
        return b == 0xC3, i
    fixed = {0xCA: ">f", 0xCB: ">d", 0xCC: ">B", 0xCD: ">H", 0xCE: ">I", 0xCF: ">Q",
             0xD0: ">b", 0xD1: ">h", 0xD2: ">i", 0xD3: ">q"}
    if b in fixed:
        fmt = fixed[b]
        size = struct.calcsize(fmt)
        return struct.unpack_from(fmt, buf, i)[0], i + size
    sized = {0xC4: (1, "bin"), 0xC5: (2, "bin"), 0xC6: (4, "bin"),
             0xC7: (1, "ext"), 0xC8: (2, "ext"), 0xC9: (4, "ext"),
             0xD9: (1, "str"), 0xDA: (2, "str"), 0xDB: (4, "str"),
             0xDC: (2, "array"), 0xDD: (4, "array"), 0xDE: (2, "map"), 0xDF: (4, "map")}
    if b in sized:
        width, kind = sized[b]
        n = int.from_bytes(buf[i:i + width], "big")
        i += width
        if kind == "array":
            return _unpack_array(buf, i, n)
        if kind == "map":
            return _unpack_map(buf, i, n)
        if kind == "ext":
            code = struct.unpack_from(">b", buf, i)[0]
            return MsgpackExt(code, bytes(buf[i + 1:i + 1 + n])), i + 1 + n
        raw = bytes(buf[i:i + n])
        return (raw.decode("utf-8") if kind == "str" else raw), i + n
    if 0xD4 <= b <= 0xD8:
        n = 1 << (b - 0xD4)
        code = struct.unpack_from(">b", buf, i)[0]
        return MsgpackExt(code, bytes(buf[i + 1:i + 1 + n])), i + 1 + n
    raise ValueError(f"msgpack: unknown type byte 0x{b:02x} at {i - 1}")


def _unpack_array(buf: bytes, i: int, n: int) -> tuple[list, int]:
    out = []
    for _ in range(n):
        value, i = _unpack(buf, i)
        out.append(value)
    return out, i


def _unpack_map(buf: bytes, i: int, n: int) -> tuple[dict, int]:
    out = {}
    for _ in range(n):
        key, i = _unpack(buf, i)
        value, i = _unpack(buf, i)
        out[key] = value
    return out, i


def msgpack_unpack(buf: bytes) -> Any:
    """Decodes one msgpack value (the subset Meshcat writes: all but timestamps)."""
    value, end = _unpack(buf, 0)
    if end != len(buf):
        raise ValueError(f"msgpack: {len(buf) - end} trailing bytes")
    return value


_COMMAND = re.compile(r'data:application/octet-binary;base64,([A-Za-z0-9+/=]+)')


def static_html_commands(html: str) -> list[dict]:
    """The Meshcat commands a `Meshcat.StaticHtml()` page replays, in order.

    Each is a dict with "type" ("set_object", "set_transform", "set_property",
    "set_animation", ...) and the command's fields.
    """
    return [msgpack_unpack(base64.b64decode(m.group(1))) for m in _COMMAND.finditer(html)]


@dataclasses.dataclass
class RecordedTracks:
    """The animation of a saved replay: per path, per property, (frame, value) keys."""

    #: Frames per second of the recording.
    fps: float
    #: tracks[path][property] = [(frame, value), ...], e.g. property "position".
    tracks: dict[str, dict[str, list[tuple[int, Any]]]]

    def keys(self, path: str, prop: str) -> list[tuple[int, Any]]:
        """The keys of one track, sorted by frame; [] if absent."""
        return sorted(self.tracks.get(path, {}).get(prop, []), key=lambda kv: kv[0])

    def value_at(self, path: str, prop: str, time: float) -> Any:
        """The key of `prop` at the frame of `time` (Meshcat's floor(t·fps)), or
        KeyError when that frame has no key."""
        frame = math.floor(time * self.fps)
        for f, v in self.keys(path, prop):
            if f == frame:
                return v
        raise KeyError(f"{path} {prop}: no key at frame {frame} (t = {time} s)")


def recorded_tracks(html: str) -> RecordedTracks:
    """The recording in a `Meshcat.StaticHtml()` page (its set_animation command).

    Raises:
        ValueError: the page has no recording (PublishRecording not called).
    """
    animations = [c for c in static_html_commands(html) if c.get("type") == "set_animation"]
    if not animations:
        raise ValueError("the page has no set_animation command: no recording was published")
    tracks: dict[str, dict[str, list]] = {}
    fps = None
    for command in animations:
        for animation in command["animations"]:
            clip = animation["clip"]
            fps = float(clip["fps"])
            per_path = tracks.setdefault(animation["path"], {})
            for track in clip["tracks"]:
                prop = track["name"].lstrip(".")
                per_path.setdefault(prop, []).extend(
                    (int(key["time"]), key["value"]) for key in track["keys"])
    return RecordedTracks(fps=fps, tracks=tracks)
