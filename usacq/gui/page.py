"""The page: live views, actions, results (NiceGUI; its JavaScript is served locally).

The page never touches a device.  Its timers read :meth:`LiveState.snapshot` (the live
image at 10 Hz, the forces, the 3D pose and the device chips at 4 Hz, the results when
they change), and its buttons hand actions to :class:`~usacq.gui.actions.Acquisition`,
which runs them in a worker thread.  STOP sits in the header, always visible.
"""

from __future__ import annotations

import base64
import re
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from usacq.gui.actions import Acquisition

__all__ = ["SCENE_FPS", "build_page"]

#: Frames per second the 3D view is drawn at (NiceGUI's scene draws continuously, 20 by
#: default). The probe's pose reaches it at 4 Hz; drawing the same scene 20 times a second
#: cost a browser without a GPU (headless chromium: software WebGL) 66 % of a core, 49 % at
#: 10, which the host's other work (the served simulator's renderer, the GUI's worker) then
#: lacked; 10 keeps the view smooth enough to turn with the mouse (docs/gui.md,
#: docs/results/gui.md).
SCENE_FPS = 10

_ROLES = {"robot": "robot", "force_sensor": "F/T sensor", "image_source": "ultrasound"}
_BARS = ("sensor", "calibrate", "align", "sweep", "compound", "evaluate")


def _plain(text: str) -> str:
    """``text`` shown as written in markdown (``normal_align`` is not italics)."""
    return re.sub(r"([\\`*_{}\[\]<>#|])", r"\\\1", str(text))


def _repeats(n: int) -> str:
    """What the alignment's repeat count means."""
    if not n:
        return "no rotation swept again"
    return f"{n} rotation(s) swept again after a fit that was not trusted"


def _data_url(data: bytes, kind: str) -> str:
    return f"data:image/{kind};base64," + base64.b64encode(data).decode("ascii")


def _line_chart(title: str, names: list[str], y_name: str, x_name: str) -> dict[str, Any]:
    return {
        "animation": False,
        "title": {"text": title, "textStyle": {"fontSize": 13}},
        "legend": {"top": 24, "data": names},
        "grid": {"left": 50, "right": 15, "top": 60, "bottom": 40},
        "xAxis": {"type": "value", "name": x_name, "nameLocation": "middle", "nameGap": 25},
        "yAxis": {"type": "value", "name": y_name},
        "series": [],
    }


def _mesh_url(acq: Acquisition, folder: Path) -> dict[str, str]:
    """STL files of the scene (skin, bones) served to the 3D view."""
    from nicegui import app

    if acq.truth is None:
        return {}
    urls = {}
    meshes = {"skin": acq.truth["skin"], **acq.truth["bones"]}
    for name, mesh in meshes.items():
        mesh.export(folder / f"{name}.stl")
        urls[name] = f"/usacq-scene/{name}.stl"
    app.add_static_files("/usacq-scene", folder)
    return urls


def build_page(acq: Acquisition) -> None:
    """Register the page at ``/`` for ``acq``."""
    from nicegui import ui

    mesh_dir = Path(tempfile.mkdtemp(prefix="usacq-gui-mesh-"))
    served: dict[str, Any] = {"meshes": None}

    @ui.page("/")
    def index() -> None:
        ui.page_title("usacq acquisition")
        seen: dict[str, Any] = {"image": -1, "version": -1, "meshes": False, "camera": False}
        controls: dict[str, Any] = {}

        # ------------------------------------------------------------ header
        with ui.header().classes("items-center gap-4 bg-slate-800 py-2 no-wrap"):
            ui.label("usacq").classes("text-xl font-bold")
            ui.label(acq.source.label).classes("text-sm opacity-80 whitespace-nowrap")
            chips = {
                r: ui.chip(f"{n}: -", icon="sensors")
                .props("outline color=white")
                .classes("text-xs whitespace-nowrap shrink-0")
                .mark(f"device-{r}")
                for r, n in _ROLES.items()
            }
            busy = ui.label("idle").classes("text-sm").mark("busy")
            ui.space()
            safety = ui.label("").classes("text-sm font-bold text-red-300 truncate min-w-0")
            safety.mark("safety")
            reset = ui.button("Reset safety", on_click=lambda: acq.reset_safety(), color="orange")
            reset.mark("reset-safety")
            reset.classes("whitespace-nowrap shrink-0")
            ui.button("STOP", on_click=lambda: acq.stop(), color="red").props(
                "size=lg icon=front_hand"
            ).classes("font-bold shrink-0").mark("stop")

        # ------------------------------------------------------------ live row
        with ui.row().classes("w-full no-wrap gap-2 items-stretch"):
            with ui.card().classes("w-[340px]"):
                ui.label("B-mode (live)").classes("font-bold")
                image = ui.interactive_image().classes("w-[320px] bg-black").mark("live-image")
                image_info = ui.label("no frame yet").classes("text-xs").mark("image-info")
            with ui.card().classes("grow"):
                forces = (
                    ui.echart(
                        _line_chart(
                            "Force on the tissue, TCP frame (N)",
                            ["Fx", "Fy", "Fz", "setpoint"],
                            "N",
                            "s",
                        )
                    )
                    .classes("w-full h-[300px]")
                    .mark("force-plot")
                )
                force_info = ui.label("").classes("text-xs").mark("force-info")
            with ui.card().classes("w-[380px]"):
                ui.label("Probe over the tissue").classes("font-bold")
                scene = ui.scene(
                    width=350,
                    height=270,
                    fps=SCENE_FPS,
                    grid=False,
                    background_color="#f4f4f4",
                    camera=ui.scene.perspective_camera(fov=45, near=0.005, far=20),
                ).mark("scene")
                with scene:
                    probe = scene.group()
                    with probe:
                        scene.box(0.045, 0.012, 0.09).move(0, 0, -0.045).material("#1f77b4")
                        scene.axes_helper(0.03)
                pose_info = ui.label("pose: -").classes("text-xs").mark("pose-info")

        # ------------------------------------------------------------ actions
        with ui.row().classes("w-full no-wrap gap-2 items-stretch"):
            with ui.card().classes("w-[560px]"):
                ui.label("Actions").classes("font-bold")
                with ui.row().classes("items-center gap-2"):
                    controls["connect"] = ui.button(
                        "Connect", on_click=lambda: _submit("connect")
                    ).mark("connect")
                    clear = None
                    if acq.source.scene is None:  # a lab's devices: the operator confirms
                        clear = ui.checkbox("probe hangs clear").mark("sensor-clear")
                        clear.tooltip("in free air, pointing down, 0.15 m clear of everything: "
                                      "the sensor calibration turns it up to 90 deg")
                    controls["sensor"] = ui.button(
                        "Calibrate sensor",
                        on_click=lambda: _submit(
                            "sensor", clear=bool(clear is None or clear.value)
                        ),
                    ).mark("sensor")
                    controls["calibrate"] = ui.button(
                        "Calibrate load", on_click=lambda: _submit("calibrate")
                    ).mark("calibrate")
                with ui.row().classes("items-center gap-2"):
                    from normal_align.procedure import PROTOCOLS

                    protocol = ui.select(list(PROTOCOLS), value="fast", label="protocol")
                    protocol.classes("w-28")
                    align_force = ui.number("force N", value=5.0, min=0.5, max=20, step=0.5)
                    align_force.classes("w-20")
                    controls["align"] = ui.button(
                        "Align",
                        on_click=lambda: _submit(
                            "align", protocol=protocol.value, force=float(align_force.value)
                        ),
                    ).mark("align")
                with ui.row().classes("items-center gap-2"):
                    tilt = ui.number("tilt deg", value=0.0, min=0, max=30, step=1).classes("w-20")
                    tilt.mark("tilt-deg")
                    tilt_axis = ui.select(["x", "y"], value="x", label="axis").classes("w-20")
                    controls["tilt"] = ui.button(
                        "Set tilt",
                        on_click=lambda: _submit(
                            "tilt", tilt_deg=float(tilt.value), axis=tilt_axis.value
                        ),
                    ).mark("tilt")
                with ui.row().classes("items-center gap-2"):
                    length = ui.number("length mm", value=30.0, min=1, max=300).classes("w-24")
                    length.mark("length")
                    speed = ui.number("speed mm/s", value=5.0, min=0.5, max=50).classes("w-24")
                    speed.mark("speed")
                    sweep_force = ui.number("force N", value=5.0, min=0.5, max=20, step=0.5)
                    sweep_force.classes("w-20")
                    controls["sweep"] = ui.button(
                        "Sweep",
                        on_click=lambda: _submit(
                            "sweep",
                            length_mm=float(length.value),
                            speed_mm_s=float(speed.value),
                            force=float(sweep_force.value),
                        ),
                    ).mark("sweep")
                with ui.row().classes("items-center gap-2"):
                    controls["compound"] = ui.button(
                        "Compound last sweep", on_click=lambda: _submit("compound")
                    ).mark("compound")
                    controls["evaluate"] = ui.button(
                        "Evaluate last sweep", on_click=lambda: _submit("evaluate")
                    ).mark("evaluate")
                if acq.source.scene is not None:
                    with ui.row().classes("items-center gap-2"):
                        controls["demo"] = ui.button(
                            "Run the demo", on_click=lambda: _submit("demo"), color="teal"
                        ).mark("demo")
                        ui.label("usacq demo's steps on their own simulated session").classes(
                            "text-xs"
                        )
                lock = ui.label("").classes("text-xs text-orange-700").mark("lock")
            with ui.card().classes("w-[300px]"):
                ui.label("Progress").classes("font-bold")
                bars = {}
                for name in _BARS:
                    ui.label(name).classes("text-xs")
                    bars[name] = ui.linear_progress(value=0, show_value=False).mark(
                        f"progress-{name}"
                    )
            with ui.card().classes("grow"):
                ui.label("Log").classes("font-bold")
                log = ui.log(max_lines=200).classes("w-full h-[230px] text-xs whitespace-pre-wrap")
                log.mark("log")

        # ------------------------------------------------------------ results
        with ui.row().classes("w-full no-wrap gap-2 items-stretch"):
            with ui.card().classes("w-[420px]"):
                ui.label("Alignment").classes("font-bold")
                curves = {
                    k: ui.echart(_line_chart(f"{k.replace('_', '-')} rotation", [], "N", "deg"))
                    .classes("w-[390px] h-[210px]")
                    .mark(f"rotation-{k}")
                    for k in ("out_of_plane", "in_plane")
                }
                estimate = ui.markdown("no estimate yet").mark("estimate")
            with ui.card().classes("w-[330px]"):
                ui.label("lambda_c of the last sweep").classes("font-bold")
                hist = (
                    ui.echart(
                        {
                            "animation": False,
                            "grid": {"left": 40, "right": 10, "top": 20, "bottom": 30},
                            "xAxis": {
                                "type": "category",
                                "data": ["0-.25", ".25-.5", ".5-.75", ".75-1"],
                            },
                            "yAxis": {"type": "value", "max": 1},
                            "series": [{"type": "bar", "data": [0, 0, 0, 0]}],
                        }
                    )
                    .classes("w-[300px] h-[200px]")
                    .mark("lambda-histogram")
                )
                lam_info = ui.label("not evaluated").classes("text-xs").mark("lambda-info")
            with ui.card().classes("w-[300px]"):
                ui.label("Last volume (middle slices)").classes("font-bold")
                slices = {
                    k: ui.image().classes("w-[260px] h-[200px]").props("fit=contain")
                    for k in "ijk"
                }
                for s in slices.values():
                    s.set_visibility(False)
            with ui.card().classes("grow"):
                ui.label("Where the files went").classes("font-bold")
                files = ui.markdown("").classes("text-xs break-all").mark("files")

        # ------------------------------------------------------------ annotation
        from usacq.gui.annotate import annotation_card

        annotation_card(acq)

        # ------------------------------------------------------------ behaviour
        def _submit(action: str, **kw: Any) -> None:
            why = acq.submit(action, **kw)
            if why is not None:
                ui.notify(f"{action}: {why}", type="warning")

        def fast() -> None:
            snap = acq.state.snapshot()
            if snap["image"] is not None and snap["image_number"] != seen["image"]:
                seen["image"] = snap["image_number"]
                image.set_source(_data_url(snap["image"], "jpeg"))
                h, w = snap["image_shape"]
                image_info.set_text(f"frame {snap['image_number']} ({w} x {h} px)")
            b = snap["values"].get("busy")
            busy.set_text(f"running: {b}" if b else "idle")
            why = acq.safety_stop()
            safety.set_text(f"SAFETY STOP: {why}" if why else "")
            reset.set_visibility(why is not None)
            for name, bar in bars.items():
                done, total = snap["progress"].get(name, (0, 1))
                if name == "sweep" and (b == "sweep" or (b == "demo" and done < total)):
                    done, total = _sweep_progress(snap), 1.0
                bar.set_value(done / total if total else 0.0)
            for name, c in controls.items():
                why = acq.can_run(name)
                c.set_enabled(why is None)
            lock.set_text(
                ""
                if acq.devices_fresh() or not acq.connected
                else "motion locked: waiting for fresh data from every device"
            )
            for line in snap["log"][len(seen.get("log", [])) :]:
                log.push(line)
            seen["log"] = snap["log"]

        def medium() -> None:
            snap = acq.state.snapshot()
            for role, chip in chips.items():
                d = snap["devices"].get(role)
                if d is None:
                    continue
                state = "fresh" if d.fresh else ("stale" if d.connected else "down")
                chip.set_text(f"{_ROLES[role]}: {d.rate:.0f} Hz {state}")
                chip.props(f"color={'green' if d.fresh else 'orange'}")
            t, f = snap["force_t"], snap["force_tcp"]
            if len(t):
                step = max(1, len(t) // 300)
                series = [
                    {
                        "type": "line",
                        "name": n,
                        "showSymbol": False,
                        "data": np.column_stack([t[::step], f[::step, k]]).round(3).tolist(),
                    }
                    for k, n in enumerate(("Fx", "Fy", "Fz"))
                ]
                sp = snap["setpoint"]
                if sp is not None:
                    series.append(
                        {
                            "type": "line",
                            "name": "setpoint",
                            "showSymbol": False,
                            "lineStyle": {"type": "dashed"},
                            "data": [[float(t[0]), sp], [0.0, sp]],
                        }
                    )
                forces.options["series"] = series
                forces.options["xAxis"]["min"] = -acq.state.force_window
                forces.options["xAxis"]["max"] = 0
                forces.update()
                force_info.set_text(
                    f"now Fx {f[-1, 0]:+.2f}  Fy {f[-1, 1]:+.2f}  Fz {f[-1, 2]:+.2f} N"
                )
            pose = snap["pose"]
            if pose is not None:
                p = pose[:3, 3]
                probe.move(*p.tolist()).rotate_R(pose[:3, :3].tolist())
                pose_info.set_text(
                    f"TCP (mm): x {p[0] * 1e3:.1f}  y {p[1] * 1e3:.1f}  z {p[2] * 1e3:.1f}"
                )
                if not seen["camera"]:
                    # look at the probe from the front right, 0.3 m away, z up
                    scene.move_camera(
                        p[0] + 0.17,
                        p[1] - 0.2,
                        p[2] + 0.12,
                        p[0],
                        p[1],
                        p[2] - 0.03,
                        up_x=0,
                        up_y=0,
                        up_z=1,
                        duration=0,
                    )
                    seen["camera"] = True
                if not seen["meshes"] and acq.truth is not None:
                    if served["meshes"] is None:
                        served["meshes"] = _mesh_url(acq, mesh_dir)
                    with scene:
                        for name, url in served["meshes"].items():
                            skin = name == "skin"
                            scene.stl(url).material(
                                "#e0a080" if skin else "#f2eedc", 0.5 if skin else 1.0
                            )
                    seen["meshes"] = True

        def slow() -> None:
            snap = acq.state.snapshot()
            if snap["version"] == seen["version"]:
                return
            seen["version"] = snap["version"]
            vals = snap["values"]
            for kind, chart in curves.items():
                c = snap["rotations"].get(kind)
                if c is None:
                    chart.options["series"] = []
                    chart.update()
                    continue
                series = [
                    {
                        "type": "scatter",
                        "name": f"measured {c.label}",
                        "symbolSize": 3,
                        "data": np.column_stack([c.angle_deg, c.force]).round(4).tolist(),
                    },
                ]
                if len(c.fit_angle_deg):
                    series.append(
                        {
                            "type": "line",
                            "name": "fit",
                            "showSymbol": False,
                            "data": np.column_stack([c.fit_angle_deg, c.fit_force])
                            .round(4)
                            .tolist(),
                        }
                    )
                # the zero crossings as vertical lines, each a legend entry of its own
                zeros = [("estimate", c.zero_deg, "#d62728", "solid")]
                if c.true_zero_deg is not None:
                    zeros.append(("truth", c.true_zero_deg, "#2ca02c", "dashed"))
                for name, x, colour, style in zeros:
                    series.append(
                        {
                            "type": "line",
                            "name": name,
                            "color": colour,
                            "data": [],
                            "markLine": {
                                "symbol": "none",
                                "silent": True,
                                "label": {"show": False},
                                "lineStyle": {"color": colour, "type": style, "width": 1.5},
                                "data": [{"xAxis": round(x, 3)}],
                            },
                        }
                    )
                chart.options["series"] = series
                chart.options["legend"]["data"] = [s["name"] for s in series]
                title = f"{kind.replace('_', '-')}: zero at {c.zero_deg:.2f} deg, {c.verdict}"
                if c.true_zero_deg is not None:
                    title += f" (truth {c.true_zero_deg:.2f})"
                chart.options["title"]["text"] = title
                chart.update()
            est = vals.get("estimate")
            if est:
                n = est["normal"]
                text = (
                    f"**normal** [{n[0]:.4f} {n[1]:.4f} {n[2]:.4f}]  \n"
                    f"**verdict** {est['verdict']} ({_repeats(est['repeats'])}), "
                    f"{est['seconds']:.1f} s of robot time"
                )
                if "true_error_deg" in est:
                    text += f"  \n**true error** {est['true_error_deg']:.2f} deg"
                if "tilt_reached_deg" in est:
                    text += (
                        f"  \n**tilt reached** {est['tilt_reached_deg']:.2f} deg from the true "
                        f"normal (requested {est.get('tilt_requested_deg', 0):g})"
                    )
                if est.get("reasons"):
                    text += "\n\n**why not ok**\n\n" + "\n".join(
                        f"- {reason}" for reason in est["reasons"]
                    )
                estimate.set_content(text)
            lam = vals.get("lambda")
            if lam:
                fractions = [0.0 if not np.isfinite(v) else round(v, 3) for v in lam["histogram"]]
                hist.options["series"][0]["data"] = fractions
                hist.update()
                lam_info.set_text(
                    f"mean lambda_c {lam['mean']:.2f} over {lam['with_bone']} frames with bone "
                    f"({lam['no_bone']} without)"
                    if lam["with_bone"]
                    else f"no frame with bone in the scene ({lam['no_bone']} frames)"
                )
            sl = vals.get("slices")
            if sl:
                for k, img in slices.items():
                    img.set_source(_data_url(sl[k], "png"))
                    img.set_visibility(True)
            err = vals.get("error")
            lines = [f"* **{role}**: `{path}`" for role, path in snap["files"].items()]
            if vals.get("sweep_result"):
                lines.append(f"* last sweep: {_plain(vals['sweep_result'])}")
            if vals.get("registration"):
                lines.append(f"* registration: {_plain(vals['registration'])}")
            if err:
                lines.append(f"* last error: {_plain(err)}")
            files.set_content("\n".join(lines))

        def _sweep_progress(snap: dict[str, Any]) -> float:
            origin = snap["values"].get("sweep_origin")
            plan = snap["values"].get("sweep_plan")
            pose = snap["pose"]
            if origin is None or plan is None or pose is None:
                return 0.0
            return float(min(1.0, np.linalg.norm(pose[:3, 3] - origin) / plan["length"]))

        ui.timer(0.1, fast)
        ui.timer(0.25, medium)
        ui.timer(0.5, slow)
