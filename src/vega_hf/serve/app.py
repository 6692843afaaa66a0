"""The Gradio app of ``vega-hf serve`` (and of ``app.py`` on a Space).

Tab "Plan": a sim scene by seed or four uploaded frames (+ past poses), an instruction typed or suggested ->
every plan on the front view and the bird's-eye view (the chosen one red), the imagined future frame, the PDM
sub-scores (sim scenes) and the instruction classifier's reading. Tab "Compare instructions": several
instructions on one scene, side by side. Bad input is answered in the status line of the tab (never a stack
trace; unexpected errors are logged on the server with their traceback and shown as one line); calls are
queued (one at a time on the one model) and report progress per denoising step.
"""

from __future__ import annotations

import logging
import os

from .core import (DEMO_IMAGE_STEPS, DEMO_STEPS, MAX_COMPARE, MAX_UPLOAD_BYTES, STRAIGHT_10MS, DemoInputError,
                   bev_view, check_instruction, front_view, panel, sim_scene, upload_scene)
from .planner import PDM_SHOWN, DemoPlanner

logger = logging.getLogger(__name__)
DEFAULT_SEED = 10000000  # the first held-out sim scene: a T-junction approach with 4 feasible intents
COMPARE_COLORS = [(255, 60, 60), (60, 140, 255), (255, 200, 0), (0, 220, 120), (230, 80, 230), (0, 220, 230)]


def _about(planner: DemoPlanner) -> str:
    return (f"**vega-hf demo** · pipeline `{planner.path.name}` on `{planner.device}` · "
            f"{planner.default_trajectories} plans per instruction, the chosen one in red. "
            f"For speed on a CPU the demo imagines the future frame with **{DEMO_IMAGE_STEPS} image grid points "
            f"by default instead of the paper's 50** (plans: {DEMO_STEPS} action grid points); the sliders under "
            "\"sampling\" change both. Sim scenes are scored with the PDM scorer (fractions, 1 = best); uploads have "
            "no map, so their plans are drawn with the sim's camera model and are not scored.")


def _message(exc: Exception) -> str:
    if isinstance(exc, ValueError):  # DemoInputError and the pipeline's own input checks name the problem
        return f"**Error:** {exc}"
    logger.exception("demo call failed")
    return f"**Error:** something went wrong on the server ({type(exc).__name__}: {str(exc)[:200]})."


def _pdm_table(result) -> list[list]:
    if result.pdm is None:
        return []
    return [[("✔ " if i == result.chosen else "") + str(i), *[round(row[k], 3) for k in PDM_SHOWN]]
            for i, row in enumerate(result.pdm)]


def _scene(source, seed, files, poses):
    return sim_scene(seed) if source == "sim scene" else upload_scene(files, poses)


def plan_call(planner: DemoPlanner, source, seed, files, poses, instruction, steps, image_steps, n, noise_seed,
              progress=None):
    """Tab "Plan" -> (front, bev, future, PDM table rows, reading, status)."""
    try:
        text = check_instruction(instruction)
        scene = _scene(source, seed, files, poses)
        if progress is not None:
            progress(0.0, "planning")
        (r,) = planner.plan(scene, [text], steps=int(steps), image_steps=int(image_steps),
                            num_trajectories=int(n), seed=int(noise_seed), progress=progress)
    except Exception as exc:  # noqa: BLE001 - every failure becomes a line in the page
        return None, None, None, [], "", _message(exc)
    pdms = f"; PDMS of the chosen plan **{r.pdm[r.chosen]['pdms']:.3f}** (route {r.route})" if r.pdm else ""
    reading = f"The chosen plan (#{r.chosen} of {len(r.plans)}): {r.reading()}{pdms}"
    status = f"Planned {scene.description}."
    return (front_view(scene, r.plans, r.chosen), bev_view(scene, r.plans, r.chosen), _enlarged(r.future_image),
            _pdm_table(r), reading, status)


def _enlarged(image, height: int = 192):
    """The imagined frame (the model's own size, e.g. 128 x 64) enlarged for the page."""
    if image is None:
        return None
    from PIL import Image

    return image.resize((image.size[0] * height // image.size[1], height), Image.BICUBIC)


def compare_call(planner: DemoPlanner, seed, chosen, extra, steps, image_steps, noise_seed, progress=None):
    """Tab "Compare" -> (gallery [(image, caption)], bev, table rows, status)."""
    try:
        texts = list(chosen or []) + [t.strip() for t in (extra or "").splitlines() if t.strip()]
        texts = [check_instruction(t) for t in dict.fromkeys(texts)]
        if len(texts) < 2:
            raise DemoInputError("Pick or type at least 2 instructions to compare (one per line).")
        if len(texts) > MAX_COMPARE:
            raise DemoInputError(f"Compare at most {MAX_COMPARE} instructions at once, got {len(texts)}.")
        scene = sim_scene(seed)
        results = planner.plan(scene, texts, steps=int(steps), image_steps=int(image_steps), seed=int(noise_seed),
                               progress=progress)
    except Exception as exc:  # noqa: BLE001
        return [], None, [], _message(exc)
    gallery, rows, chosen_plans = [], [], []
    for k, r in enumerate(results):
        color = COMPARE_COLORS[k % len(COMPARE_COLORS)]
        front = front_view(scene, r.plans[[r.chosen]], None, colors=[color])
        images = [front] + ([r.future_image] if r.future_image is not None else [])
        gallery.append((panel(images, f"{k + 1}. {r.instruction}"), f"{k + 1}. {r.instruction}"))
        chosen_plans.append(r.plans[r.chosen])
        pdms = round(r.pdm[r.chosen]["pdms"], 3) if r.pdm else None
        follows = "" if r.follows is None else ("yes" if r.follows else "no")
        rows.append([k + 1, r.instruction, r.labels["speed"], r.labels["turn"], r.labels["lane_change"], follows,
                     pdms])
    bev = bev_view(scene, chosen_plans, None, colors=COMPARE_COLORS)
    return gallery, bev, rows, f"Compared {len(texts)} instructions on {scene.description}."


def suggestions_for(seed):
    """(dropdown choices, status) for a scene seed."""
    try:
        return list(sim_scene(seed).suggestions), ""
    except Exception as exc:  # noqa: BLE001
        return [], _message(exc)


def build_app(pipeline: str | None = None, device: str | None = None, planner: DemoPlanner | None = None):
    """The ``gradio.Blocks`` app (queued: one call at a time, up to 32 waiting)."""
    import gradio as gr

    planner = planner or DemoPlanner(pipeline, device)
    first = list(sim_scene(DEFAULT_SEED).suggestions)
    with gr.Blocks(title="vega-hf: instruction-based driving", analytics_enabled=False) as demo:
        gr.Markdown(_about(planner), elem_id="about")
        with gr.Tab("Plan", id="plan"):
            with gr.Row():
                with gr.Column(scale=1):
                    source = gr.Radio(["sim scene", "upload frames"], value="sim scene", label="scene",
                                      elem_id="source")
                    seed = gr.Number(DEFAULT_SEED, precision=0, label="sim scene seed", elem_id="seed")
                    files = gr.File(file_count="multiple", label="upload: 4 front frames, oldest first",
                                    elem_id="frames")
                    poses = gr.Textbox(STRAIGHT_10MS, label="upload: past poses, x y heading x 4 (m, rad); blank: none "
                                       "(for a model trained to plan without them)",
                                       elem_id="poses")
                    suggested = gr.Dropdown(first, value=None, label="suggested instructions", elem_id="suggested")
                    instruction = gr.Textbox("", label="instruction", placeholder="e.g. Turn left at the junction.",
                                             elem_id="instruction")
                    with gr.Accordion("sampling", open=False):
                        steps = gr.Slider(2, 50, DEMO_STEPS, step=1, label="action grid points")
                        image_steps = gr.Slider(2, 50, DEMO_IMAGE_STEPS, step=1, label="image grid points")
                        n = gr.Slider(1, 16, planner.default_trajectories, step=1, label="plans")
                        noise = gr.Number(0, precision=0, label="noise seed")
                    go = gr.Button("Plan", variant="primary", elem_id="plan-button")
                with gr.Column(scale=2):
                    status = gr.Markdown("", elem_id="status")
                    with gr.Row():
                        front = gr.Image(label="front view at t0 + plans", type="pil", elem_id="front")
                        bev = gr.Image(label="bird's-eye view + plans", type="pil", elem_id="bev")
                    future = gr.Image(label="the future frame the model imagines (+4 s)", type="pil",
                                      elem_id="future")
                    reading = gr.Markdown("", elem_id="reading")
                    table = gr.Dataframe(headers=["plan"] + [c.upper() for c in PDM_SHOWN], label="PDM sub-scores",
                                         elem_id="pdm", interactive=False)
            seed.change(lambda s: _choices(gr, s), seed, [suggested, status])
            suggested.change(lambda t: t or gr.update(), suggested, instruction)

            def on_plan(*values, progress=gr.Progress()):
                return plan_call(planner, *values, progress=progress)

            go.click(on_plan, [source, seed, files, poses, instruction, steps, image_steps, n, noise],
                     [front, bev, future, table, reading, status])
        with gr.Tab("Compare instructions", id="compare"):
            with gr.Row():
                with gr.Column(scale=1):
                    cseed = gr.Number(DEFAULT_SEED, precision=0, label="sim scene seed", elem_id="compare-seed")
                    picks = gr.CheckboxGroup(first, value=first[:3], label="suggested", elem_id="compare-picks")
                    extra = gr.Textbox("", lines=3, label="more instructions, one per line", elem_id="compare-extra")
                    csteps = gr.Slider(2, 50, DEMO_STEPS, step=1, label="action grid points")
                    cimage = gr.Slider(2, 50, DEMO_IMAGE_STEPS, step=1, label="image grid points")
                    cnoise = gr.Number(0, precision=0, label="noise seed")
                    cgo = gr.Button("Compare", variant="primary", elem_id="compare-button")
                with gr.Column(scale=2):
                    cstatus = gr.Markdown("", elem_id="compare-status")
                    cbev = gr.Image(label="bird's-eye view: each instruction's chosen plan", type="pil",
                                    elem_id="compare-bev")
                    gallery = gr.Gallery(label="front view + imagined future, per instruction", columns=2,
                                         elem_id="compare-gallery")
                    ctable = gr.Dataframe(headers=["#", "instruction", "speed", "turn", "lane change",
                                                   "follows intent", "PDMS"], elem_id="compare-table",
                                          interactive=False)
            cseed.change(lambda s: _checkbox_choices(gr, s), cseed, [picks, cstatus])

            def on_compare(*values, progress=gr.Progress()):
                return compare_call(planner, *values, progress=progress)

            cgo.click(on_compare, [cseed, picks, extra, csteps, cimage, cnoise], [gallery, cbev, ctable, cstatus])
    demo.queue(default_concurrency_limit=1, max_size=32)
    return demo


def _choices(gr, seed):
    choices, status = suggestions_for(seed)
    return gr.update(choices=choices, value=None), status


def _checkbox_choices(gr, seed):
    choices, status = suggestions_for(seed)
    return gr.update(choices=choices, value=choices[:3]), status


def launch(demo, host: str = "127.0.0.1", port: int | None = None, share: bool = False, **kwargs):
    """Start the server (blocking unless ``prevent_thread_lock=True``); uploads are capped server-side too."""
    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
    return demo.launch(server_name=host, server_port=port, share=share, show_error=False, ssr_mode=False,
                       max_file_size=MAX_UPLOAD_BYTES, quiet=True, **kwargs)
