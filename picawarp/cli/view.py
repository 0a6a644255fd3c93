"""python -m picawarp.view RUN: a run's fields in the browser, live (viser).

Orbit with the mouse; "stylized" switches between stage 1 and the stylized field; "lambda" and
"Apply lambda" stylize stage 1 again by the guided method at that lambda (in the background, the
other settings those of the run's stylization) and show the result. Frames are rendered at
``--move-res`` while the camera moves and at ``--res`` once it rests
(``picawarp.train.viewing``: the cameras, the fields and the frames; this module is the page).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from pathlib import Path

import torch

from picawarp import checks
from picawarp.cli import common
from picawarp.stylize.guided import GuidedConfig
from picawarp.train import viewing
from picawarp.train.checkpoint import resolve_device
from picawarp.warp_ops import bridge

INSTALL_HINT = 'pip install -e ".[viewer]"'
# pixels across a frame's long side: (while moving, at rest) on each device
DEFAULT_RES = {"cpu": (96, 256), "cuda": (256, 1024)}
UP = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}
LAMBDA_MAX = 2.0


def import_viser():
    try:
        import viser
    except ImportError:
        raise checks.UserError(f"the viewer needs viser, which is not installed: {INSTALL_HINT}") from None
    return viser


def build_parser():
    p = common.ArgumentParser(prog="python -m picawarp.view",
                              description="A run's fields in the browser: orbit the scene, switch "
                                          "between stage 1 and the stylized field, stylize again "
                                          "at another lambda. Needs the viewer extra: "
                                          f"{INSTALL_HINT}",
                              formatter_class=common.formatter)
    p.add_argument("run", help="run folder (stage1.pt, checkpoint.pt)")
    p.add_argument("--stylized", default=None, metavar="CHECKPOINT",
                   help="the stylized field to show (e.g. RUN/stylized/checkpoint.pt); default "
                        "RUN/checkpoint.pt when it holds a stylization")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (0.0.0.0: every interface, visible to the network)")
    p.add_argument("--port", type=checks.nonnegative_int, default=8080,
                   help="port to serve on (the next free one if taken; 0: any free port)")
    p.add_argument("--res", type=checks.positive_int, default=None,
                   help="pixels across a frame's long side once the camera rests "
                        f"(default: {DEFAULT_RES['cpu'][1]} on the CPU, {DEFAULT_RES['cuda'][1]} on a GPU)")
    p.add_argument("--move-res", type=checks.positive_int, default=None,
                   help="pixels across a frame's long side while the camera moves "
                        f"(default: {DEFAULT_RES['cpu'][0]} on the CPU, {DEFAULT_RES['cuda'][0]} on a GPU)")
    p.add_argument("--stylize-res", type=checks.positive_int, default=None,
                   help="lattice of a new stylization (Apply lambda); default: the run's (128)")
    p.add_argument("--up", choices=sorted(UP), default="+z", help="the scene's up axis for orbiting")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--threads", type=checks.positive_int, default=None,
                   help="torch threads on the CPU (default: torch's; 1 renders faster on a CPU "
                        "busy with other work)")
    return p


class Viewer:
    """The page: a viser server, its controls, and a :class:`viewing.FrameLoop` per browser tab."""

    def __init__(self, fields: viewing.RunFields, host: str = "127.0.0.1", port: int = 8080,
                 move_res: int = 96, rest_res: int = 256, up=(0, 0, 1), verbose: bool = False):
        viser = import_viser()
        self.fields, self.move_res, self.rest_res = fields, move_res, rest_res
        self.loops: dict[int, viewing.FrameLoop] = {}
        self.which = viewing.STYLIZED if viewing.STYLIZED in fields.names else viewing.STAGE1
        self._render_lock = threading.Lock()  # one frame at a time, whichever tab it is for
        self._stylizing = threading.Lock()
        self._status_extra = ""  # the status line's second part: the latest stylization's news
        self.server = viser.ViserServer(host=host, port=port, label="picawarp", verbose=verbose)
        self.server.scene.set_up_direction(tuple(float(v) for v in up))
        eye, target = viewing.home_camera(fields.box, up)
        self.server.initial_camera.position = tuple(eye)
        self.server.initial_camera.look_at = tuple(target)
        self.server.initial_camera.up = tuple(float(v) for v in up)
        self.server.initial_camera.fov = math.radians(40)
        self._controls()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    # ---- controls

    def _controls(self):
        gui = self.server.gui
        have = viewing.STYLIZED in self.fields.names
        self.stylized_box = gui.add_checkbox("stylized", self.which == viewing.STYLIZED,
                                             disabled=not have,
                                             hint="on: the stylized field (stage 2); off: stage 1")
        self.stylized_box.on_update(
            lambda event: self.show(viewing.STYLIZED if event.target.value else viewing.STAGE1))
        lam = GuidedConfig.lam
        styl = self.fields.field(viewing.STYLIZED) if have else None
        if styl is not None and styl.stylize_config and "lam" in styl.stylize_config:
            lam = float(styl.stylize_config["lam"])
        self.lambda_slider = gui.add_slider("lambda", min=0.0, max=LAMBDA_MAX, step=0.05,
                                            initial_value=min(lam, LAMBDA_MAX),
                                            hint="cubeness strength of the guided stylization")
        self.apply_button = gui.add_button("Apply lambda",
                                           hint="stylize stage 1 again at this lambda (the guided method)")
        self.apply_button.on_click(lambda _: self.apply_lambda(float(self.lambda_slider.value)))
        self.status = gui.add_markdown(self._status_text())

    def _status_text(self, extra: str = "") -> str:
        loops = list(self.loops.values())
        times = loops[0].last_seconds if loops else {}
        parts = [f"**{self.which}**"]
        for key, res in (("move", self.move_res), ("rest", self.rest_res)):
            if times.get(key) is not None:
                parts.append(f"{res} px: {times[key]:.2f} s")
        return " · ".join(parts) + (f"\n\n{extra}" if extra else "")

    def _set_status(self, extra: str = ""):
        self._status_extra = extra
        self.status.content = self._status_text(extra)

    def show(self, which: str):
        if which not in self.fields.names:
            self._set_status("no stylized field yet: apply a lambda")
            return
        self.which = which
        for loop in list(self.loops.values()):
            loop.update(which=which)
        self._set_status(self._status_extra)

    def apply_lambda(self, lam: float, wait: bool = False):
        """Stylize stage 1 again at ``lam`` on a thread of its own (``wait``: join it)."""
        if not self._stylizing.acquire(blocking=False):
            return None
        self.apply_button.disabled = True
        thread = threading.Thread(target=self._restylize, args=(lam,), daemon=True,
                                  name="picawarp-view-stylize")
        thread.start()
        if wait:
            thread.join()
        return thread

    def _restylize(self, lam: float):
        t0, shown = time.perf_counter(), [0.0]

        def progress(it, total):
            if time.perf_counter() - shown[0] > 0.5:
                shown[0] = time.perf_counter()
                self._set_status(f"stylizing at lambda {lam:g}: iteration {it} of at most {total}")

        try:
            self._set_status(f"stylizing at lambda {lam:g}: extracting the stage-1 surface")
            summary = self.fields.restylize(lam, progress)
            self._set_status(f"lambda {lam:g} applied in {time.perf_counter() - t0:.1f} s "
                             f"(mesh cubeness {summary['cubeness_denoised']:.3f} -> "
                             f"{summary['cubeness_stylized_mesh']:.3f}); to keep it: "
                             f"`python -m picawarp.stylize RUN --lambda {lam:g}`")
            self.stylized_box.disabled = False
            self.stylized_box.value = True  # its on_update shows the new field
            self.show(viewing.STYLIZED)
        except Exception as e:  # shown on the page; the viewer goes on with the fields it has
            self._set_status(f"stylizing at lambda {lam:g} failed: {type(e).__name__}: {e}")
        finally:
            self.apply_button.disabled = False
            self._stylizing.release()

    # ---- browser tabs

    def _connect(self, client):
        def send(frame, rest):
            client.scene.set_background_image(frame, format="jpeg", jpeg_quality=90 if rest else 60)
            if rest:
                self.status.content = self._status_text(self._status_extra)

        loop = viewing.FrameLoop(self.fields, send, self.move_res, self.rest_res, which=self.which,
                                 render_lock=self._render_lock)
        self.loops[client.client_id] = loop

        @client.camera.on_update
        def _(camera):
            aspect = camera.image_width / camera.image_height if camera.image_height else 1.0
            loop.update(viewing.Camera.from_opencv(camera.wxyz, camera.position, camera.fov, aspect))

    def _disconnect(self, client):
        loop = self.loops.pop(client.client_id, None)
        if loop is not None:
            loop.stop()

    def stop(self):
        for loop in list(self.loops.values()):
            loop.stop()
        self.server.stop()


def start_viewer(run, *, stylized=None, host="127.0.0.1", port=8080, res=None, move_res=None,
                 stylize_res=None, up="+z", device="auto", verbose=False) -> Viewer:
    """Load the run's fields and serve them (the server runs on threads of its own)."""
    if not Path(run).is_dir():
        raise checks.UserError(f"run folder {run} does not exist")
    for option, value in (("--res", res), ("--move-res", move_res)):
        if value is not None:
            checks.check_image_size(value, value, option)
    import_viser()  # before the fields load: a missing extra is said at once
    device = resolve_device(device)
    bridge.init_warp()
    fields = viewing.RunFields.from_run(run, stylized, device, stylize_res)
    moving, rest = DEFAULT_RES["cuda" if device.type == "cuda" else "cpu"]
    return Viewer(fields, host, port, move_res or min(moving, res or moving), res or rest,
                  UP[up], verbose)


def main(argv=None):
    @common.main_wrapper
    def _main(argv):
        args = build_parser().parse_args(argv)
        if args.threads:
            torch.set_num_threads(args.threads)
        viewer = start_viewer(args.run, stylized=args.stylized, host=args.host, port=args.port,
                              res=args.res, move_res=args.move_res, stylize_res=args.stylize_res,
                              up=args.up, device=args.device)
        fields = " | ".join(viewer.fields.names)
        print(f"picawarp viewer: {fields} of {args.run} at {viewer.url} "
              f"({viewer.move_res} px moving, {viewer.rest_res} px at rest); Ctrl+C stops it",
              file=sys.stderr)
        try:
            while True:
                time.sleep(3600)
        finally:
            viewer.stop()

    return _main(argv)


if __name__ == "__main__":
    main()
