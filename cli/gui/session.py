"""`flow gui`'s session: the clip, the placement, previews, anchors, tracking and the
look, over the flow's store (what the HTTP API of cli/gui/server.py calls)."""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

import dag

LOOK_STAGES = ("srgb", "blend")     # what /api/look shows: relit (enhanced), or also smoothed
MESH_EXTS = (".obj", ".glb", ".gltf", ".ply", ".stl")   # MeshCfg's files (a .ply may be 3DGS)
PICK_KEYS = ("impl", "kind", "path")    # the `splat` keys the page's bracelet pick sets


class GuiError(ValueError):
    """A request or a config the GUI cannot use (one line)."""


def _frame_index(v, T: int, what: str) -> int:
    """A frame index 0 <= i < T from a JSON value: an integer, or a float or string holding
    one (`5`, `5.0`, `"5"`); anything else (null, 5.5, true, "x") is a GuiError."""
    try:
        f = float(v)
        ok = not isinstance(v, bool) and f.is_integer()
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise GuiError(f"{what}: expected a frame index (an integer), got {v!r}")
    if not 0 <= f < T:
        raise GuiError(f"{what}: frame {int(f)} is outside the clip's {T} frames")
    return int(f)


def _rounded(points) -> list:
    """[[x, y], ...] px rounded to 0.01, the precision the GUI keeps and `save` writes."""
    return [[round(float(x), 2), round(float(y), 2)] for x, y in np.asarray(points, np.float64)]


def _ply_properties(path: Path) -> list[str]:
    """The vertex property names in a PLY file's header (its data is not read); GuiError when
    the file does not start like a PLY."""
    names, element = [], None
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise GuiError(f"splat: {path} is not a PLY file (no 'ply' header)")
        for _ in range(10000):                      # a header is a few dozen lines
            words = f.readline().split()
            if not words or words == [b"end_header"]:
                break
            if words[0] == b"element" and len(words) > 1:
                element = words[1]
            elif words[0] == b"property" and element == b"vertex":
                names.append(words[-1].decode("utf-8", "replace"))
    return names


def splat_pick(req: dict) -> dict:
    """The `splat` keys for the page's pick {kind: a built-in bracelet} or {path: a file}:
    {impl: builtin, kind} | {impl: ply, path} for a 3DGS PLY (its header has the Gaussians'
    properties) | {impl: mesh, path} for a mesh (MESH_EXTS). GuiError (one line) for an unknown
    kind, a missing file, a folder or another file type."""
    from stages.splat._bracelets import BRACELET_KINDS
    from stages.splat.gaussians import REQUIRED_FIELDS

    kind, path = req.get("kind"), req.get("path")
    if (kind is None) == (path is None):
        raise GuiError("splat: give kind (a built-in bracelet) or path (a file), not both")
    if kind is not None:
        if kind not in BRACELET_KINDS:
            raise GuiError(f"splat: unknown kind {kind!r}; built-in kinds: "
                           f"{', '.join(BRACELET_KINDS)}")
        return {"impl": "builtin", "kind": kind}
    if not isinstance(path, str) or not path.strip():
        raise GuiError(f"splat: path: expected a file name, got {path!r}")
    p = Path(path.strip()).expanduser()
    if not p.exists():
        raise GuiError(f"splat: file not found: {p}")
    if not p.is_file():
        raise GuiError(f"splat: {p} is not a file")
    ext = p.suffix.lower()
    if ext not in MESH_EXTS:
        raise GuiError(f"splat: {p.name}: unsupported file type {ext or '(no extension)'}; "
                       f"use a 3DGS .ply or a mesh: {', '.join(MESH_EXTS)}")
    try:
        gaussian = ext == ".ply" and set(REQUIRED_FIELDS) <= set(_ply_properties(p))
    except OSError as e:
        raise GuiError(f"splat: cannot read {p}: {e.strerror or e}") from None
    return {"impl": "ply" if gaussian else "mesh", "path": str(p)}


def marks(shown, hidden: list, flag, confidence=None) -> list[dict]:
    """The frame slider's marks of a tracking, one per marked frame in order:
    {t, kind: hidden | fading | flagged, why}. hidden: opacity 0 (shown f[T]), with the reason
    of its run in the pose stage's `hidden` [{frames: [a, b], why}]; fading: 0 < opacity < 1
    next to hidden frames; flagged: shown, but PnP could not solve the frame (flag u8[T] 1
    interpolated, 2 held). confidence f[T] (optional) is added to `why`."""
    shown, flag = np.asarray(shown, np.float64), np.asarray(flag)
    why = {}
    for h in hidden:
        a, b = h["frames"]
        why.update({i: h["why"] for i in range(int(a), int(b) + 1)})
    held = {1: "pose interpolated (too few PnP inliers)",
            2: "pose held from the nearest solved frame (too few PnP inliers)"}
    out = []
    for i in range(len(shown)):
        if shown[i] <= 0:
            m = {"t": i, "kind": "hidden", "why": f"hidden: {why.get(i, 'too little support')}"}
        elif shown[i] < 1:
            m = {"t": i, "kind": "fading", "why": f"fading next to hidden frames "
                                                  f"(opacity {shown[i]:.2f})"}
        elif flag[i] != 0:
            m = {"t": i, "kind": "flagged", "why": held.get(int(flag[i]), f"flag {flag[i]}")}
        else:
            continue
        if confidence is not None and math.isfinite(float(confidence[i])):
            m["why"] += f"; confidence {float(confidence[i]):.2f}"
        out.append(m)
    return out


@dataclass
class _Look:
    """A background run of the flow until a look stage for one placement (`Session.look`)."""

    plan: object
    stage: str
    started: float = field(default_factory=time.monotonic)
    finished: float | None = None
    cached: bool = False
    error: str | None = None
    frames: object = None                           # the stage's frames once it is done


@dataclass
class Placement:
    """What `place: manual` reads: wrist centre, two forearm points, apparent wrist width (the
    depth follows from it and the bracelet's inner radius), roll, pitch, scale, frame.

    The fields are `ManualCfg`'s keys of those names (stages/geometry/place.py): `from_dict`
    validates with ManualCfg itself, so bounds and defaults are the place stage's own; the GUI
    adds only what needs the clip (frame count, centre inside the frame) and a width."""

    frame: int
    center: list
    elbow: list
    hand: list
    width_px: float
    roll_deg: float
    pitch_deg: float
    scale: float

    @classmethod
    def from_dict(cls, d: dict, T: int, W: int, H: int) -> "Placement":
        """From a JSON-like dict (numbers may be strings); missing roll_deg, pitch_deg, scale
        take ManualCfg's defaults. Points are rounded to 0.01 px and the other numbers to 4
        decimals, the precision `save` writes: what the GUI previews and tracks is then
        exactly what the saved config holds (same values, same cache keys)."""
        from pydantic import ValidationError

        from stages.geometry.place import ManualCfg

        try:
            v = {"frame": _frame_index(d["frame"], T, "placement"),
                 "width_px": float(d["width_px"])}
            for k in ("center", "elbow", "hand"):
                if not isinstance(d[k], (list, tuple)):
                    raise TypeError(f"{k} is not a list")
                v[k] = [float(x) for x in d[k]]
            v.update({k: float(d[k]) for k in ("roll_deg", "pitch_deg", "scale") if k in d})
        except GuiError:
            raise
        except (KeyError, TypeError, ValueError, OverflowError) as e:
            raise GuiError(f"placement: expected keys {', '.join(PLACEMENT_KEYS)} with numbers "
                           f"({type(e).__name__}: {e})") from None
        for k in ("center", "elbow", "hand"):
            if len(v[k]) != 2 or not all(math.isfinite(x) for x in v[k]):
                raise GuiError(f"placement: {k} must be [x, y]")
            v[k] = [round(x, 2) for x in v[k]]
        for k in [k for k in ("width_px", "roll_deg", "pitch_deg", "scale") if k in v]:
            if not math.isfinite(v[k]):
                raise GuiError(f"placement: {k} must be a finite number, got {v[k]}")
            v[k] = round(v[k], 4)
        if not (0 <= v["center"][0] < W and 0 <= v["center"][1] < H):
            raise GuiError(f"placement: center {v['center']} is outside the {W}x{H} frame")
        try:
            c = ManualCfg(**v)
        except ValidationError as e:
            err = e.errors()[0]
            raise GuiError(f"placement: {'.'.join(map(str, err['loc']))}: "
                           f"{err['msg'].lower()} (got {err.get('input')!r})") from None
        return cls(**{k: getattr(c, k) for k in PLACEMENT_KEYS})

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in PLACEMENT_KEYS}


PLACEMENT_KEYS = tuple(f.name for f in fields(Placement))   # the place keys the GUI writes


@dataclass
class Session:
    """The GUI's state for one config (or one point of a sweep) and the work behind the API."""

    config_path: Path
    overrides: list = field(default_factory=list)
    store: str | None = None
    point: str | None = None

    def __post_init__(self):

        self.config_path = Path(self.config_path)
        self.lock = threading.RLock()
        self.splat: dict | None = None      # the page's bracelet pick (PICK_KEYS), if any
        self.looks: dict[str, _Look] = {}   # final-look runs by what they were asked for
        self._values = self._read_values()
        self.cfg = self._config()
        p = dag.plan(self.cfg, until="camera", store=self.store)
        self.plan_store = p.store
        self._run(p)
        self.camera = self._group(p, "camera")
        self.frames = self.camera["frames"]
        self.T, self.H, self.W = self.frames.shape[:3]
        self.K = np.asarray(self.camera["K"][:], np.float64)
        self.fps = float(self._group(p, "decode").attrs.get("fps") or 30.0)
        self.gauss = self._gaussians(self.cfg)
        self.place_cfg = self.cfg.stages["place"][1]
        self.placement = self._initial_placement()
        self.anchors: list | None = (None if getattr(self.place_cfg, "anchors", None) is None
                                     else [list(map(float, a)) for a in self.place_cfg.anchors])
        self.anchors_source = "auto" if self.anchors is None else "config"
        self.tracked: dict | None = None        # {"placement": dict, "anchors", poses, tracks}

    # -- config -----------------------------------------------------------------------------
    def _read_values(self) -> dict:
        from dag import ConfigError
        from executor import config_points

        self.sweep, pts = config_points(self.config_path)
        if not self.sweep:
            return pts[0][1]
        points = dict(pts)
        if self.point is None or self.point not in points:
            raise ConfigError(f"gui: {self.config_path} is a sweep; choose a point with "
                              f"--point, one of: {', '.join(points)}")
        return points[self.point]

    def _config(self, values: dict | None = None, pick: dict | None = None):
        """The config of `values` (default: the file's or the point's) with the bracelet
        `pick` (default: the page's, if any), then the command line's overrides, less those of
        `splat` that the pick replaces or that its implementation does not know."""

        values = json.loads(json.dumps(self._values if values is None else values))
        pick = self.splat if pick is None else pick
        pairs = dag.parse_set(list(self.overrides))
        if pick is not None:
            values["splat"] = self._splat_section(values.get("splat") or {}, pick)
            known = dag.REGISTRY["splat"].impls[pick["impl"]].config.model_fields
            pairs = [(k, v) for k, v in pairs if not k.startswith("splat.")
                     or (k[6:] not in PICK_KEYS and k[6:].split(".")[0] in known)]
        return dag.load_config(values=values, overrides=pairs)

    @staticmethod
    def _splat_section(base: dict, pick: dict | None) -> dict:
        """The `splat` section with the pick: the same implementation keeps the section's
        other keys, another one starts a section of its own (as `--set splat.impl=` does)."""

        if pick is None:
            return dict(base)
        if base.get("impl", dag.REGISTRY["splat"].default) == pick["impl"]:
            return {**base, **pick}
        return dict(pick)

    def _gaussians(self, cfg):
        """The bracelet's Gaussians of this config (runs the splat stage if needed)."""
        from stages.splat.gaussians import from_view

        ps = dag.plan(cfg, until="splat", store=self.store)
        try:
            self._run(ps)
        except dag.FlowError as e:
            raise GuiError(str(e)) from None
        return from_view(self._group(ps, "splat"))

    def splat_info(self) -> dict:
        """{impl, kind | path} of the bracelet in use."""
        si, c = self.cfg.stages["splat"]
        out = {"impl": si.impl}
        out.update({k: getattr(c, k) for k in ("kind", "path") if hasattr(c, k)})
        return out

    def set_splat(self, req: dict) -> dict:
        """Pick the bracelet (`splat_pick`): runs the splat stage for it (a failure leaves the
        pick as it was); previews, track and look use it from then on, `save` writes it."""
        pick = splat_pick(req)
        cfg = self._config(pick=pick)
        t0 = time.perf_counter()
        gauss = self._gaussians(cfg)
        with self.lock:
            self.splat, self.cfg, self.gauss = pick, cfg, gauss
        return {"splat": self.splat_info(), "gaussians": int(gauss.n),
                "seconds": round(time.perf_counter() - t0, 2)}

    def _run(self, p) -> None:
        import executor

        executor.run(p, quiet=True)

    @staticmethod
    def _group(p, name):
        return p.store.artifact(name, p.nodes[name].key).group()

    def _initial_placement(self) -> Placement:
        """From the config's manual keys; else from what its `place` stage finds (the demo's
        true pose, the hand detector); else the frame's centre, forearm left to right."""
        from stages.geometry import _place

        c = self.place_cfg
        si = self.cfg.stages["place"][0]
        r_in = _place.inner_radius(self.gauss.means, getattr(c, "scale", 1.0) if c else 1.0)
        if c is not None and si.impl == "manual":
            width = c.width_px
            if width is None and c.depth is not None:
                width = _place.width_at_depth(self.K, r_in, c.depth)
            if width is not None:
                return Placement(c.frame, list(c.center), list(c.elbow), list(c.hand),
                                 float(width), c.roll_deg, c.pitch_deg, c.scale)
        if c is not None and si.impl != "manual":
            try:
                p = dag.plan(self.cfg, until="place", store=self.store)
                self._run(p)
                art = self._group(p, "place")
                if "placement" in art.attrs:            # e.g. `place: hand`
                    d = dict(art.attrs["placement"])
                    d.setdefault("frame", c.frame)
                    return Placement.from_dict(d, self.T, self.W, self.H)
                P1 = np.asarray(art["pose"][:], np.float64)
                d = _place.placement_from_pose(self.K, P1)
                width = _place.width_at_depth(self.K, r_in, float(P1[2, 3]))
                return Placement(c.frame, d["center"], d["elbow"], d["hand"], width,
                                 float(d["roll_deg"]), float(d["pitch_deg"]), c.scale)
            except (dag.FlowError, ValueError):
                pass
        cx, cy = self.W / 2, self.H / 2
        d = {"frame": 0, "center": [cx, cy], "elbow": [cx - self.W / 6, cy],
             "hand": [cx + self.W / 6, cy], "width_px": self.W / 8}
        return Placement.from_dict(d, self.T, self.W, self.H)     # ManualCfg's roll, pitch, scale

    def state(self) -> dict:
        from stages.splat._bracelets import BRACELET_KINDS

        with self.lock:
            return {"frames": self.T, "width": self.W, "height": self.H, "fps": self.fps,
                    "placement": self.placement.as_dict(), "anchors": self.anchors,
                    "anchors_source": self.anchors_source, "config": str(self.config_path),
                    "point": self.point, "tracked": self._tracked_for(self.placement) is not None,
                    "splat": self.splat_info(), "kinds": list(BRACELET_KINDS)}

    # -- rendering --------------------------------------------------------------------------
    def pose_of(self, pl: Placement) -> np.ndarray:
        from stages.geometry import _place

        z = _place.depth_from_width(self.K, _place.inner_radius(self.gauss.means, pl.scale),
                                    pl.width_px)
        try:
            return _place.pose_from_placement(self.K, pl.center, pl.elbow, pl.hand, z,
                                              roll_deg=pl.roll_deg, pitch_deg=pl.pitch_deg)
        except _place.PlaceError as e:
            raise GuiError(str(e)) from None

    def _tracked_for(self, pl: Placement):
        tr = self.tracked
        if (tr is None or tr["placement"] != pl.as_dict()
                or tr["anchors"] != self._config_anchors() or tr["splat"] != self.splat):
            return None
        return tr

    def marks(self) -> dict:
        """The frame slider's marks (`marks`) of the session placement's tracking."""
        with self.lock:
            tr = self._tracked_for(self.placement)
        return {"tracked": tr is not None, "frames": self.T,
                "marks": [] if tr is None else tr["marks"]}

    def preview(self, pl: Placement, t: int) -> tuple[np.ndarray, dict]:
        """(u8[H,W,3] frame t with the bracelet, info): at the placement frame the bracelet
        sits at the placement's pose; elsewhere at the tracked pose when this placement was
        tracked, else at the placement's pose (info["posed_by"] says which)."""
        from stages.common.frames import blend_u8
        from stages.common.proxy import cylinder_depth
        from stages.geometry import _place
        from stages.geometry.place import _Common
        from stages.splat.raster import render

        t = _frame_index(t, self.T, "preview")
        t0 = time.perf_counter()
        P = self.pose_of(pl)
        posed_by = "placement"
        tr = self._tracked_for(pl)
        op = 1.0
        if t != pl.frame and tr is not None:
            P, posed_by = tr["poses"][t], "tracking"
            op = float(tr["shown"][t]) if "shown" in tr else 1.0
        frame = np.array(self.frames[t])
        if op <= 0:                        # the pose stage hides the bracelet on this frame
            info = {"posed_by": "hidden (too little support)", "box": None, "ms": 0.0}
            if tr is not None:
                info["tracks"] = tr["tracks"][t].tolist()
                info["visible"] = tr["visible"][t].astype(bool).tolist()
            return frame, info
        r_px, z_range = _place.forearm_proxy(self.place_cfg or _Common(),
                                             _place.inner_radius(self.gauss.means, pl.scale))
        fr = render(self.gauss, viewmat=P, K=self.K, width=self.W, height=self.H, scale=pl.scale)
        if fr.box is not None:
            x0, y0, x1, y1 = fr.box
            c = (slice(y0, y1), slice(x0, x1))
            full = fr.full(self.H, self.W)
            D = cylinder_depth(self.K, P, r_px, z_range, self.H, self.W, far=np.inf)
            m = full["alpha"][c] * ~(full["depth"][c] > D[c] + 1e-4) * op   # behind the forearm
            blend_u8(frame[None, y0:y1, x0:x1], m[None], np.clip(full["color"][c], 0, 1)[None])
        info = {"posed_by": posed_by, "box": list(fr.box) if fr.box else None,
                "ms": round(1000 * (time.perf_counter() - t0), 1)}
        if tr is not None:
            info["tracks"] = tr["tracks"][t].tolist()
            info["visible"] = tr["visible"][t].astype(bool).tolist()
        return frame, info

    # -- anchors ----------------------------------------------------------------------------
    def _check_px(self, p) -> list:
        try:
            x, y = float(p[0]), float(p[1])
        except (TypeError, ValueError, IndexError):
            raise GuiError(f"anchors: expected a point [x, y], got {p!r}") from None
        if not (0 <= x < self.W and 0 <= y < self.H):
            raise GuiError(f"anchors: point [{x:.1f}, {y:.1f}] is outside the "
                           f"{self.W}x{self.H} frame")
        return [round(x, 2), round(y, 2)]         # the precision `save` writes

    def _config_anchors(self) -> list | None:
        """The anchors the config gets (what `track` runs with and `save` writes): the edited
        or the config's own list; None (the place stage's own choice) when they are auto or
        just detected, since detecting shows that choice without pinning it."""
        if self.anchors is None or self.anchors_source in ("auto", "detected"):
            return None
        return [list(a) for a in self.anchors]

    def edit_anchors(self, req: dict) -> dict:
        """op add {point} | move {index, point} | delete {index} | set {anchors} | detect
        {placement} (the `place` stage's own choice for this placement) | auto (back to it)."""
        op = req.get("op")
        with self.lock:
            if op == "detect":
                pl = Placement.from_dict(req.get("placement") or self.placement.as_dict(),
                                         self.T, self.W, self.H)
                self.anchors = self._detect(pl)
                self.anchors_source = "detected"
            elif op == "auto":
                self.anchors, self.anchors_source = None, "auto"
            elif op == "set":
                given = req.get("anchors") or []
                if not isinstance(given, list):
                    raise GuiError(f"anchors: expected a list of points [x, y], got {given!r}")
                self.anchors = [self._check_px(p) for p in given]
                self.anchors_source = "edited"
            elif op in ("add", "move", "delete"):
                if self.anchors is None:
                    self.anchors = self._detect(self.placement)
                if op == "add":
                    self.anchors.append(self._check_px(req.get("point")))
                else:
                    i = req.get("index")
                    if (not isinstance(i, int) or isinstance(i, bool)
                            or not 0 <= i < len(self.anchors)):
                        raise GuiError(f"anchors: no anchor {i!r} (there are "
                                       f"{len(self.anchors)})")
                    if op == "move":
                        self.anchors[i] = self._check_px(req.get("point"))
                    else:
                        del self.anchors[i]
                self.anchors_source = "edited"
            else:
                raise GuiError(f"anchors: unknown op {op!r}; use add, move, delete, set, "
                               "detect or auto")
            return {"anchors": self.anchors, "anchors_source": self.anchors_source}

    def _config_for(self, pl: Placement, anchors, pick: dict | None = None):
        """The config with `place: manual` at this placement (the place section's other keys
        that manual knows are kept) and the bracelet pick (default: the page's), then the
        command line's overrides."""
        from stages.geometry.place import ManualCfg

        values = json.loads(json.dumps(self._values))
        sec = {k: v for k, v in (values.get("place") or {}).items()
               if k in ManualCfg.model_fields and k not in PLACEMENT_KEYS
               and k not in ("depth", "anchors")}
        sec.update(impl="manual", depth=None, anchors=anchors, **pl.as_dict())
        values["place"] = sec
        return self._config(values, pick)

    def _detect(self, pl: Placement) -> list:

        p = dag.plan(self._config_for(pl, None), until="place", store=self.store)
        try:
            self._run(p)
        except dag.FlowError as e:
            raise GuiError(str(e)) from None
        return _rounded(self._group(p, "place")["anchors"][:])

    # -- tracking ---------------------------------------------------------------------------
    def track(self, pl: Placement) -> dict:
        """Run the flow until `pose` with this placement (and the current anchors), in the
        config's store: what `flow run` will reuse once the placement is saved."""

        with self.lock:
            anchors, pick = self._config_anchors(), self.splat
        p = dag.plan(self._config_for(pl, anchors, pick), until="pose", store=self.store)
        t0 = time.perf_counter()
        try:
            self._run(p)
        except dag.FlowError as e:
            raise GuiError(str(e)) from None
        g = self._group(p, "pose")
        tr = {"placement": pl.as_dict(), "anchors": anchors, "splat": pick,
              "poses": np.asarray(g["poses"][:], np.float64),
              "tracks": np.asarray(g["tracks"][:], np.float32),
              "visible": np.asarray(g["visible"][:]).astype(bool)}
        if "shown" in g:
            tr["shown"] = np.asarray(g["shown"][:], np.float64)
        flag = np.asarray(g["flag"][:])
        shown = tr.get("shown", np.ones(self.T))
        hidden = list(g.attrs.get("hidden") or [])
        tr["marks"] = marks(shown, hidden, flag,
                            np.asarray(g["confidence"][:]) if "confidence" in g else None)
        with self.lock:
            self.tracked = tr
            self.placement = pl
            if self.anchors_source == "detected":     # show the ones this placement got
                self.anchors = _rounded(self._group(p, "place")["anchors"][:])
        from stages.geometry._safe import summary

        return {"frames": self.T, "flagged": int((flag != 0).sum()),
                "median_reproj_px": g.attrs.get("median_reproj_px"),
                "seconds": round(time.perf_counter() - t0, 2),
                "shown": [round(float(v), 3) for v in shown],
                "hidden": hidden, "hidden_summary": summary(hidden), "marks": tr["marks"]}

    # -- the final look ---------------------------------------------------------------------
    def look(self, pl: Placement, t, stage: str = "srgb") -> tuple[np.ndarray | None, dict]:
        """(u8[H,W,3] frame t of `stage` for this placement, info), or (None, progress) while
        the flow runs until that stage in a background thread; the first request for a
        placement (with the current anchors and bracelet) starts the run. The engine runs
        each stage for the whole clip, so once it is done every frame is read from the store
        (and from the store's cache by a later session). A failed run raises its one line
        once; the next request starts it again."""

        t = _frame_index(t, self.T, "look")
        if stage not in LOOK_STAGES:
            raise GuiError(f"look: stage {stage!r}: use {' or '.join(LOOK_STAGES)}")
        with self.lock:
            anchors, pick = self._config_anchors(), self.splat
            ident = to_json({"placement": pl.as_dict(), "anchors": anchors, "splat": pick,
                             "stage": stage})
            job = self.looks.get(ident)
        if job is None:                             # planning hashes code: not under the lock
            p = dag.plan(self._config_for(pl, anchors, pick), until=stage, store=self.store)
            with self.lock:
                job = self.looks.get(ident)
                if job is None:
                    job = self.looks[ident] = _Look(p, stage)
                    if p.store.artifact(stage, p.nodes[stage].key).is_done():
                        job.finished, job.cached = job.started, True
                    else:
                        threading.Thread(target=self._look_run, args=(job,), daemon=True,
                                         name="flow-gui-look").start()
        with self.lock:
            if job.error is not None:
                self.looks.pop(ident, None)
                raise GuiError(f"look: {job.error}")
        if job.finished is None:
            return None, self._look_progress(job)
        if job.frames is None:
            job.frames = self._group(job.plan, stage)["frames"]
        return np.asarray(job.frames[t]), {
            "stage": stage, "t": t, "cached": job.cached,
            "seconds": round(job.finished - job.started, 2)}

    def _look_run(self, job: _Look) -> None:

        try:
            self._run(job.plan)
        except (ValueError, dag.FlowError) as e:
            job.error = _one_line(e)
        except Exception as e:                      # noqa: BLE001 - reported to the page
            job.error = f"{type(e).__name__}: {_one_line(e)}"
        else:
            job.finished = time.monotonic()

    def _look_progress(self, job: _Look) -> dict:
        """{state: running, stage, done, of, running: the first stage not done and its
        chunks, seconds}: how far the look's run is."""

        p = job.plan
        done = [n for n, node in p.nodes.items()
                if p.store.artifact(n, node.key).is_done()]
        now = next((n for n in p.nodes if n not in done), job.stage)
        st = dag.state_of(p, now)["state"]
        return {"state": "running", "stage": job.stage, "done": len(done), "of": len(p.nodes),
                "running": now if not st.startswith("partial") else f"{now} ({st})",
                "seconds": round(time.monotonic() - job.started, 1), "whole_clip": True}

    # -- save -------------------------------------------------------------------------------
    def save(self, pl: Placement) -> dict:
        """Write `place: manual` with this placement (and edited anchors) into the config
        file, and the bracelet picked in the page (`_write_splat`), keeping its other keys and
        comments; a sweep point's keys go under the sweep's
        `points: {name: {...}}`. The values are written as they are, not rounded here:
        `Placement.from_dict` and the anchor edits round as they come in, so the saved config
        is the one `track` ran (its stages stay cached) and just-detected anchors stay
        unpinned (`_config_anchors`)."""
        from ruamel.yaml import YAML
        from ruamel.yaml.comments import CommentedSeq

        def flow_list(v):
            seq = CommentedSeq(v)
            seq.fa.set_flow_style()
            return seq

        with self.lock:
            anchors, pick = self._config_anchors(), self.splat
        self._config_for(pl, anchors, pick)         # validates before anything is written
        yaml = YAML()
        yaml.preserve_quotes = True
        doc = yaml.load(self.config_path.read_text()) or {}
        d = pl.as_dict()
        d["center"], d["elbow"], d["hand"] = (flow_list([float(v) for v in d[k]])
                                              for k in ("center", "elbow", "hand"))
        for k in ("width_px", "roll_deg", "pitch_deg", "scale"):
            d[k] = float(d[k])
        if anchors is not None:
            anchors = [flow_list([float(x), float(y)]) for x, y in anchors]
        if self.sweep:
            pts = doc.setdefault("points", {})
            sec = pts.setdefault(self.point, {})
            sec["place.impl"] = "manual"
            for k, v in d.items():
                sec[f"place.{k}"] = v
            sec["place.anchors"] = anchors
        else:
            sec = doc.get("place")
            if sec is None:
                doc["place"] = sec = {}
            if sec.get("impl", "auto") != "manual":
                from stages.geometry.place import ManualCfg

                for k in list(sec):                   # keys the manual impl does not know
                    if k != "impl" and k not in ManualCfg.model_fields:
                        del sec[k]
            sec["impl"] = "manual"
            for k in ("depth",):
                if k in sec:
                    del sec[k]
            for k, v in d.items():
                sec[k] = v
            if anchors is None:
                if "anchors" in sec:
                    del sec["anchors"]
            else:
                sec["anchors"] = anchors
        if pick is not None:
            self._write_splat(doc, pick)
        tmp = self.config_path.with_name(f".{self.config_path.name}.partial")
        with open(tmp, "w") as f:
            yaml.dump(doc, f)
        tmp.replace(self.config_path)
        with self.lock:
            self.placement = pl
            self._values = self._read_values()
        return {"saved": str(self.config_path), "placement": json.loads(json.dumps(d)),
                "anchors": json.loads(json.dumps(anchors)), "point": self.point,
                "splat": self.splat_info()}

    def _write_splat(self, doc, pick: dict) -> None:
        """Put the pick into the YAML document `doc` so that it reads back as the section
        `_splat_section` makes: the same implementation sets the pick's keys (the section's
        others and their comments stay), another one replaces the section. A sweep point gets
        `splat.KEY` keys, or one `splat:` mapping in place of the point's `splat.*` keys."""

        base = self._values.get("splat") or {}
        same = base.get("impl", dag.REGISTRY["splat"].default) == pick["impl"]
        new = self._splat_section(base, pick)
        if self.sweep:
            sec = doc["points"][self.point]
            if same:
                for k, v in pick.items():
                    sec[f"splat.{k}"] = v
            else:
                for k in [k for k in sec if k == "splat" or k.startswith("splat.")]:
                    del sec[k]
                sec["splat"] = new
            return
        sec = doc.get("splat")
        if sec is None:
            doc["splat"] = sec = {}
        for k in [k for k in sec if k not in new]:
            del sec[k]
        for k, v in new.items():
            if sec.get(k) != v:
                sec[k] = v


# ------------------------------------------------------------------------------- the server


def _plain(v):
    """v with numpy arrays and scalars as lists and Python numbers, tuples as lists, and NaN
    and ±inf as None (a lost track's coordinates): what JSON can carry."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def to_json(obj) -> str:
    """Strict JSON (what the page's JSON.parse reads): non-finite numbers become null, and
    anything `_plain` misses raises rather than writing `NaN`."""
    return json.dumps(_plain(obj), allow_nan=False)


def _one_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [repr(e)])[0]
