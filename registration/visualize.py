"""Seeing a registration: the pipeline's stages streamed to rerun.

:func:`registration.register` talks to a :class:`Visualizer`. The base class does nothing (and
costs nothing), so the pipeline has no ``if visualize:`` branches; :class:`RerunVisualizer`
logs every stage to a rerun recording. rerun is imported only when a :class:`RerunVisualizer`
is made.

What a :class:`RerunVisualizer` logs (entity paths; ``stage`` and ``icp_iteration`` timelines):

- ``world/target/raw``, ``world/source/raw`` (the input scans, the source where it starts),
  ``world/target/down``, ``world/source/down`` (downsampled at the scale the global stage ran);
- ``world/correspondences/inliers`` and ``.../outliers``: feature correspondences as line
  strips from the source keypoint moved by the global estimate to its target keypoint, a capped,
  seeded subset when there are many; ``world/keypoints/source`` and ``world/keypoints/target``;
- ``world/source/global`` and ``world/source/final``: the source moved by the global estimate
  and by the final transform; ``world/transforms/global`` and ``world/transforms/final``:
  ``Transform3D`` with axes;
- ``metrics/ransac/inliers`` (inliers of the best hypothesis against the RANSAC iteration, on
  the ``ransac_iteration`` timeline), ``metrics/icp/fitness`` and ``metrics/icp/rmse`` per ICP
  iteration, ``metrics/time/<stage>`` seconds per stage;
- ``result`` (the result as text) and ``config`` (the configuration, as JSON text and
  ``AnyValues``); a default blueprint: three 3-D views (the aligned scans, the correspondences
  under the global estimate, the input), the time series and the result.

Colours: target grey-blue, source orange, the source under the global estimate yellow, under
the final transform green; inlier correspondences green, outliers red.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidInputError

__all__ = ["Visualizer", "RerunVisualizer", "rerun_visualizer", "check_viewer_url", "IcpCallback"]

log = logging.getLogger(__name__)

_VIEWER_URL_PREFIXES = ("rerun+http://", "rerun+https://", "rerun://")

FloatArray = NDArray[np.float64]
# (iteration, T_target_source, fitness, inlier_rmse) after each ICP iteration
IcpCallback = Callable[[int, FloatArray, float, float], None]

TARGET = (90, 140, 220)
SOURCE = (240, 140, 40)
GLOBAL = (235, 210, 40)
FINAL = (60, 200, 90)
INLIER = (60, 210, 90)
OUTLIER = (220, 60, 60)


class Visualizer:
    """The pipeline's view of a visualiser. Every method does nothing: subclass and override.

    Points are (N, 3) float64; ``source`` points are in the source frame, ``target`` points in
    the target frame; transforms are 4x4 ``T_target_source``.
    """

    def configuration(self, config: Any) -> None:
        """The registration's configuration (a :class:`registration.settings.Settings`)."""

    def scans(self, source: FloatArray, target: FloatArray) -> None:
        """The input scans, after invalid points were dropped."""

    def downsampled(self, voxel_size: float, source: FloatArray, target: FloatArray) -> None:
        """The clouds the global stage works on, downsampled at ``voxel_size``."""

    def correspondences(self, source: FloatArray, target: FloatArray, source_idx: NDArray[np.int64],
                        target_idx: NDArray[np.int64], T_target_source: FloatArray, threshold: float) -> None:
        """Correspondences ``source[source_idx[k]]`` <-> ``target[target_idx[k]]`` between the
        downsampled clouds (each in its own frame), the global estimate, and the inlier
        distance under which it explains a pair."""

    def global_estimate(self, T_target_source: FloatArray, source: FloatArray,
                        progress: tuple[tuple[int, int], ...]) -> None:
        """The global estimate, the downsampled source, and the engine's (iteration, inliers)
        of each new best hypothesis."""

    def refinement(self) -> IcpCallback | None:
        """ICP starts: a function it calls after every iteration, or None (ICP then runs in one
        call)."""
        return None

    def timings(self, timings: dict[str, float]) -> None:
        """Seconds per stage."""

    def result(self, T_target_source: FloatArray, source: FloatArray, summary: dict[str, Any]) -> None:
        """The final transform, the downsampled source, and the result's JSON summary."""

    def close(self) -> None:
        """Flush and release the sink."""


class RerunVisualizer(Visualizer):
    """Logs each stage to ``recording`` (a ``rerun.RecordingStream`` with a sink set).

    ``max_points`` caps each logged cloud and ``max_lines`` the correspondence lines (seeded
    random subsets, ``seed``), so that large scans do not make logging the bottleneck.
    """

    def __init__(self, recording: Any, *, max_points: int = 150_000, max_lines: int = 2_000,
                 seed: int = 0, layout: str = "registration") -> None:
        import rerun as rr

        if max_points < 1 or max_lines < 1:
            msg = f"max_points and max_lines must be >= 1, got {max_points} and {max_lines}"
            raise InvalidInputError(msg)
        self._rr = rr
        self.recording = recording
        self.max_points = int(max_points)
        self.max_lines = int(max_lines)
        self.seed = int(seed)
        self._stage = 0
        self._icp_iteration = 0
        if layout not in ("registration", "fit"):
            msg = f"layout must be 'registration' or 'fit', got {layout!r}"
            raise InvalidInputError(msg)
        self._send_blueprint(layout)

    # --- helpers -------------------------------------------------------------------------------

    def _next_stage(self, name: str) -> None:
        self.recording.set_time("stage", sequence=self._stage)
        self.recording.log("stages", self._rr.TextLog(name))
        self._stage += 1

    def _cap(self, points: FloatArray, cap: int) -> FloatArray:
        pts = np.asarray(points, dtype=np.float64)
        if pts.shape[0] <= cap:
            return pts
        keep = np.sort(np.random.default_rng(self.seed).choice(pts.shape[0], cap, replace=False))
        return pts[keep]

    def _points(self, path: str, points: FloatArray, color: tuple[int, int, int], radius: float) -> None:
        pts = self._cap(points, self.max_points).astype(np.float32)
        self.recording.log(path, self._rr.Points3D(pts, colors=color, radii=radius))

    def _transform(self, path: str, t: FloatArray, length: float) -> None:
        rr = self._rr
        t = np.asarray(t, dtype=np.float64)
        self.recording.log(path, rr.Transform3D(translation=t[:3, 3], mat3x3=t[:3, :3]),
                           rr.TransformAxes3D(axis_length=length))

    def _send_blueprint(self, layout: str) -> None:
        import rerun.blueprint as rrb

        if layout == "fit":
            self.recording.send_blueprint(rrb.Blueprint(
                rrb.Horizontal(
                    rrb.Spatial3DView(name="points: inliers green, outliers red; the model", origin="world"),
                    rrb.Vertical(
                        rrb.TimeSeriesView(name="RANSAC: inliers of the best hypothesis", origin="metrics/ransac"),
                        rrb.TextDocumentView(name="result", origin="result"),
                    ),
                    column_shares=[3, 1],
                ),
                collapse_panels=True,
            ))
            return
        bp = rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial3DView(name="aligned: target and the source under the final transform",
                                      origin="world",
                                      contents=["+ world/target/raw", "+ world/source/final",
                                                "+ world/transforms/final"]),
                    rrb.Spatial3DView(name="correspondences under the global estimate (green: inliers)",
                                      origin="world",
                                      contents=["+ world/target/down", "+ world/keypoints/**",
                                                "+ world/correspondences/**", "+ world/transforms/global"]),
                    rrb.Spatial3DView(name="input: both scans where they start", origin="world",
                                      contents=["+ world/target/raw", "+ world/source/raw"]),
                    row_shares=[3, 3, 2],
                ),
                rrb.Vertical(
                    rrb.TimeSeriesView(name="RANSAC: inliers of the best hypothesis", origin="metrics/ransac"),
                    rrb.TimeSeriesView(name="ICP: fitness and RMSE", origin="metrics/icp"),
                    rrb.TimeSeriesView(name="time per stage (s)", origin="metrics/time"),
                    rrb.TextDocumentView(name="result", origin="result"),
                ),
                column_shares=[3, 2],
            ),
            rrb.TimePanel(timeline="stage", play_state="following"),
            collapse_panels=True,
        )
        self.recording.send_blueprint(bp)

    @staticmethod
    def _moved(points: FloatArray, t: FloatArray) -> FloatArray:
        t = np.asarray(t, dtype=np.float64)
        return np.asarray(points, dtype=np.float64) @ t[:3, :3].T + t[:3, 3]

    def _radius(self, points: FloatArray) -> float:
        pts = np.asarray(points)
        if pts.shape[0] < 2:
            return 0.01
        extent = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
        return max(extent / 1500.0, 1e-6)

    # --- the pipeline's calls ------------------------------------------------------------------

    def configuration(self, config: Any) -> None:
        rr = self._rr
        self._next_stage("configuration")
        config = config.model_dump(mode="json", by_alias=True) if hasattr(config, "model_dump") else dict(config)
        text = json.dumps(config, indent=2, default=str)
        self.recording.log("config", rr.TextDocument(text, media_type=rr.MediaType.TEXT))
        flat = {k: (json.dumps(v, default=str) if isinstance(v, (dict, list, tuple)) else v)
                for k, v in config.items()}
        self.recording.log("config", rr.AnyValues(**{k: v for k, v in flat.items() if v is not None}))

    def scans(self, source: FloatArray, target: FloatArray) -> None:
        self._next_stage("input")
        r = self._radius(target)
        self._points("world/target/raw", target, TARGET, r)
        self._points("world/source/raw", source, SOURCE, r)
        self._scale = r

    def downsampled(self, voxel_size: float, source: FloatArray, target: FloatArray) -> None:
        self._next_stage(f"preprocess (voxel {voxel_size:.4g})")
        r = max(voxel_size / 6.0, 1e-6)
        self._points("world/target/down", target, TARGET, r)
        self._points("world/source/down", source, SOURCE, r)
        self._scale = r

    def correspondences(self, source: FloatArray, target: FloatArray, source_idx: NDArray[np.int64],
                        target_idx: NDArray[np.int64], T_target_source: FloatArray, threshold: float) -> None:
        rr = self._rr
        self._next_stage("matching")
        si, ti = np.asarray(source_idx, dtype=np.int64), np.asarray(target_idx, dtype=np.int64)
        if si.shape != ti.shape:
            msg = f"correspondences: {si.shape[0]} source and {ti.shape[0]} target indices"
            raise InvalidInputError(msg)
        moved = self._moved(np.asarray(source, dtype=np.float64)[si], T_target_source)
        tgt = np.asarray(target, dtype=np.float64)[ti]
        mask = np.linalg.norm(moved - tgt, axis=1) <= threshold
        r = getattr(self, "_scale", self._radius(tgt))
        self._points("world/keypoints/source", moved, GLOBAL, r * 1.5)
        self._points("world/keypoints/target", tgt, TARGET, r * 1.5)
        rng = np.random.default_rng(self.seed)
        for name, sel, color in (("inliers", mask, INLIER), ("outliers", ~mask, OUTLIER)):
            idx = np.flatnonzero(sel)
            if idx.size > self.max_lines:
                idx = np.sort(rng.choice(idx, self.max_lines, replace=False))
            strips = np.stack([moved[idx], tgt[idx]], axis=1).astype(np.float32)
            self.recording.log(f"world/correspondences/{name}",
                               rr.LineStrips3D(strips, colors=color, radii=r / 3.0))

    def global_estimate(self, T_target_source: FloatArray, source: FloatArray,
                        progress: tuple[tuple[int, int], ...]) -> None:
        rr = self._rr
        for it, inl in progress:
            self.recording.set_time("ransac_iteration", sequence=int(it))
            self.recording.log("metrics/ransac/inliers", rr.Scalars(float(inl)))
        self.recording.disable_timeline("ransac_iteration")
        self._next_stage("global")
        r = getattr(self, "_scale", self._radius(source))
        self._points("world/source/global", self._moved(source, T_target_source), GLOBAL, r)
        self._transform("world/transforms/global", T_target_source, 20.0 * r)

    def refinement(self) -> IcpCallback | None:
        rr = self._rr
        self._next_stage("refine")

        def on_iteration(i: int, t: FloatArray, fitness: float, rmse: float) -> None:
            # each iteration also advances `stage`, so the ICP curves read along that timeline too
            self.recording.set_time("stage", sequence=self._stage)
            self._stage += 1
            self.recording.set_time("icp_iteration", sequence=self._icp_iteration)
            self._icp_iteration += 1
            self.recording.log("metrics/icp/fitness", rr.Scalars(float(fitness)))
            if math.isfinite(rmse):
                self.recording.log("metrics/icp/rmse", rr.Scalars(float(rmse)))

        return on_iteration

    def timings(self, timings: dict[str, float]) -> None:
        rr = self._rr
        self.recording.disable_timeline("icp_iteration")
        for stage, seconds in timings.items():
            self.recording.log(f"metrics/time/{stage}", rr.Scalars(float(seconds)))

    def result(self, T_target_source: FloatArray, source: FloatArray, summary: dict[str, Any]) -> None:
        rr = self._rr
        self.recording.disable_timeline("icp_iteration")
        self._next_stage("result")
        r = getattr(self, "_scale", self._radius(source))
        self._points("world/source/final", self._moved(source, T_target_source), FINAL, r)
        self._transform("world/transforms/final", T_target_source, 20.0 * r)
        verdict = "trusted" if summary.get("success") else "NOT trusted"
        lines = [f"# Registration: {verdict}", ""]
        for key in ("fitness", "inlier_rmse", "num_inliers", "num_correspondences"):
            if key in summary:
                lines.append(f"- **{key}**: {summary[key]}")
        if "failure" in summary:
            lines.append(f"- **failure**: {summary['failure']}")
        t = np.asarray(T_target_source)
        lines += ["", "T_target_source:", "```", np.array2string(t, precision=5, suppress_small=True), "```"]
        timings = summary.get("timings", {})
        if timings:
            lines += ["", "| stage | seconds |", "|---|---|"]
            lines += [f"| {k} | {v:.4f} |" for k, v in timings.items()]
        self.recording.log("result", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN))
        self.recording.log("result", rr.AnyValues(success=bool(summary.get("success")),
                                                  fitness=float(summary.get("fitness", 0.0))))

    def model_fit(self, kind: str, points: FloatArray, result: Any) -> None:
        """A robust model fit (``scanreg fit``): the points, inliers and outliers coloured, the
        model (plane patch and normal, line segment, or sphere), the engine's progress and a
        summary. ``result`` is a :class:`registration.robust.RansacResult`."""
        rr = self._rr
        pts = np.asarray(points, dtype=np.float64)
        mask = np.asarray(result.inlier_mask, dtype=bool)
        for it, inl in result.progress:
            self.recording.set_time("ransac_iteration", sequence=int(it))
            self.recording.log("metrics/ransac/inliers", rr.Scalars(float(inl)))
        self.recording.disable_timeline("ransac_iteration")
        self._next_stage("fit")
        r = self._radius(pts)
        self._points("world/fit/inliers", pts[mask], INLIER, r)
        self._points("world/fit/outliers", pts[~mask], OUTLIER, r)
        inl = pts[mask] if mask.any() else pts
        if kind == "plane":
            a, b, c, d = (float(x) for x in result.model)
            n = np.array([a, b, c])
            centre = inl.mean(axis=0)
            centre = centre - (n @ centre + d) * n  # onto the plane
            u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
            u /= np.linalg.norm(u)
            w = np.cross(n, u)
            half = float(np.percentile(np.abs((inl - centre) @ np.stack([u, w]).T), 98)) or 1.0
            corners = [centre + half * (su * u + sw * w) for su, sw in ((-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1))]
            self.recording.log("world/fit/model", rr.LineStrips3D([np.array(corners)], colors=FINAL, radii=r * 2))
            self.recording.log("world/fit/normal", rr.Arrows3D(origins=[centre], vectors=[n * half * 0.3],
                                                               colors=FINAL))
        elif kind == "line":
            point, direction = (np.asarray(x, dtype=np.float64) for x in result.model)
            s = (inl - point) @ direction
            seg = np.stack([point + s.min() * direction, point + s.max() * direction])
            self.recording.log("world/fit/model", rr.LineStrips3D([seg], colors=FINAL, radii=r * 2))
        elif kind == "sphere":
            cx, cy, cz, radius = (float(x) for x in result.model)
            self.recording.log("world/fit/model", rr.Ellipsoids3D(centers=[[cx, cy, cz]],
                                                                  half_sizes=[[radius, radius, radius]],
                                                                  colors=FINAL))
        else:
            msg = f"unknown model kind {kind!r}; known: plane, line, sphere"
            raise InvalidInputError(msg)
        lines = [f"# {kind} fit", "", f"- **model**: {np.asarray(result.model, dtype=object).tolist()}",
                 f"- **inliers**: {result.num_inliers} of {pts.shape[0]}",
                 f"- **iterations**: {result.num_iterations} (stopped: {result.stop_reason.value})",
                 f"- **time**: {result.elapsed * 1e3:.1f} ms"]
        self.recording.log("result", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN))

    def close(self) -> None:
        self.recording.flush()
        self.recording.disconnect()


# An HTTP/2 client's connection preface and an empty SETTINGS frame (RFC 9113, 3.4 and 6.5): a
# viewer's gRPC server answers with a SETTINGS frame of its own
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


def check_viewer_url(url: str, what: str = "connect", *, timeout: float = 2.0, wait: float = 0.0) -> None:
    """Raise :class:`InvalidInputError` for a rerun viewer URL that is malformed, where nothing
    listens, or where what listens does not answer as a viewer's gRPC server does (an HTTP/2
    SETTINGS frame within ``timeout`` seconds, after a TLS handshake for ``rerun+https://`` and
    ``rerun://`` URLs), when the URL gives a port. Rerun itself keeps retrying an absent viewer
    for 7 s, then fails the recording; on a listener that is not a viewer (an HTTP/1 server, a
    port that only accepts) it waited for ever when the recording ended. A refused connection is
    tried again for ``wait`` seconds (a viewer that is still starting)."""
    import socket
    import time
    import urllib.parse

    if not url.startswith(_VIEWER_URL_PREFIXES):
        msg = f"{what} must look like rerun+http://127.0.0.1:9876/proxy, got {url!r}"
        raise InvalidInputError(msg)
    try:
        parts = urllib.parse.urlsplit(url.removeprefix("rerun+"))
        host, port = parts.hostname, parts.port
    except ValueError as exc:
        msg = f"{what} {url}: not a URL ({exc})"
        raise InvalidInputError(msg) from None
    if not host:
        msg = f"{what} {url}: no host in the URL"
        raise InvalidInputError(msg)
    if port is None:  # rerun picks it: the recording's own errors tell
        return
    give_up = time.monotonic() + wait
    while True:
        try:
            conn = socket.create_connection((host, port), timeout=timeout)
            break
        except OSError as exc:
            if isinstance(exc, ConnectionRefusedError) and time.monotonic() < give_up:
                time.sleep(0.1)
                continue
            msg = f"{what} {url}: no rerun viewer answers there ({exc.strerror or exc})"
            raise InvalidInputError(msg) from None
    deadline = time.monotonic() + timeout
    if not url.startswith("rerun+http://"):  # TLS (rerun:// is rerun+https://): the handshake first
        conn = _tls(conn, host, deadline, f"{what} {url}", timeout)
    head, ended = b"", "nothing"
    with conn:
        try:
            conn.sendall(_H2_PREFACE)
            while len(head) < 9:
                conn.settimeout(max(deadline - time.monotonic(), 1e-3))  # one deadline, however it trickles
                got = conn.recv(9 - len(head))
                if not got:
                    ended = "nothing, then closed the connection"
                    break
                head += got
        except OSError as exc:  # a timeout, a reset: what was read says
            if not isinstance(exc, TimeoutError):
                ended = f"nothing, then {exc.strerror or exc}"
    # a frame header: 24-bit length, type 4 (SETTINGS), flags, stream 0
    if len(head) < 9 or head[3] != 4 or head[5:9] != b"\x00\x00\x00\x00":
        said = ended if not head else repr(head[:9])
        msg = (f"{what} {url}: something listens there but is not a rerun viewer "
               f"(it answered an HTTP/2 greeting with {said} within {timeout:g} s)")
        raise InvalidInputError(msg)


def _tls(conn: Any, host: str, deadline: float, where: str, timeout: float) -> Any:
    """``conn`` after a TLS handshake (offering HTTP/2), done by ``deadline`` (``time.monotonic``),
    or :class:`InvalidInputError` naming ``where`` and why it failed. The certificate is not
    checked: the question is whether a viewer answers there, and rerun checks it itself."""
    import ssl
    import time

    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.check_hostname = False
    ctx.verify_mode = ssl.CERT_NONE
    ctx.set_alpn_protocols(["h2"])
    try:
        conn.settimeout(max(deadline - time.monotonic(), 1e-3))
        return ctx.wrap_socket(conn, server_hostname=host)
    except (ssl.SSLError, OSError) as exc:
        conn.close()
        why = "no answer" if isinstance(exc, TimeoutError) else (
            getattr(exc, "reason", None) or exc.strerror or exc)
        msg = (f"{where}: something listens there but is not a rerun viewer "
               f"(no TLS handshake within {timeout:g} s: {why})")
        raise InvalidInputError(msg) from None


def rerun_visualizer(*, save: str | Path | None = None, connect: str | None = None,
                     application_id: str = "scanreg", recording_id: str | None = None,
                     max_points: int = 150_000, max_lines: int = 2_000, seed: int = 0,
                     layout: str = "registration", check: bool = True) -> RerunVisualizer:
    """A :class:`RerunVisualizer` writing the recording to ``save`` (an ``.rrd`` file) or
    streaming it to a viewer at ``connect`` (``rerun+http://HOST:PORT/proxy``); exactly one.

    Nothing is bound or reached but the file or address given. ``connect`` is first checked
    with :func:`check_viewer_url`, a refused connection tried again for 5 s as rerun does (a
    viewer that is still starting), unless ``check`` is False (a caller that checked it
    already): rerun would otherwise find an absent viewer out 7 s into the recording, and a
    listener that is not a viewer never.
    """
    import uuid

    import rerun as rr

    if (save is None) == (connect is None):
        msg = "give exactly one rerun sink: save=FILE.rrd or connect=URL"
        raise InvalidInputError(msg)
    if connect is not None and check:
        check_viewer_url(str(connect), "rerun URL", wait=5.0)
    rec = rr.RecordingStream(application_id, recording_id=recording_id or str(uuid.uuid4()))
    if save is not None:
        path = Path(save)
        if not path.parent.exists():
            msg = f"cannot write the recording {path}: folder {path.parent} does not exist"
            raise InvalidInputError(msg)
        rec.save(str(path))
    else:
        url = str(connect)
        if not url.startswith(_VIEWER_URL_PREFIXES):
            msg = f"rerun URL must look like rerun+http://127.0.0.1:9876/proxy, got {url!r}"
            raise InvalidInputError(msg)
        rec.connect_grpc(url)
    log.debug("rerun sink: %s", save or connect)
    return RerunVisualizer(rec, max_points=max_points, max_lines=max_lines, seed=seed, layout=layout)
