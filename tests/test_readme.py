"""Every Python code block of the README runs as written, in order, in one namespace, from a scratch folder.

Placeholders that stand for a user's own data are filled from fixtures (the README says so where they appear):

| README text | filled with |
|---|---|
| ``src/vega_hf/assets/vega-sim`` (relative to a clone) | the embedded folder's absolute path |
| ``/data/openscene`` | an OpenScene tree of 1 sim scene (``vega-hf sim export-navsim --split navtrain``) |
| ``navtrain_rule.jsonl`` | written by the README's own ``vega-hf annotate rule-based`` command on that tree |
| ``navtrain_vlm.jsonl`` | a VLM-format annotation file (one instruction per scene; no VLM runs in the tests) |
| ``num_proc=8`` | ``num_proc=None`` (1 scene) |

The ``vega-hf plan ... --past-poses`` command of the README then plans from the image files the blocks wrote.
"""

import json
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

from vega_hf.commands.cli import main as cli_main
from vega_hf.commands.demo import embedded_pipeline_path

README = Path(__file__).parents[1] / "README.md"
EMBEDDED = "src/vega_hf/assets/vega-sim"


def blocks(kind: str) -> list[str]:
    return re.findall(rf"^```{kind}\n(.*?)^```", README.read_text(encoding="utf-8"), flags=re.S | re.M)


def command(prefix: str) -> list[str]:
    """The README bash command starting with ``prefix``, as argv (line continuations joined)."""
    for block in blocks("bash"):
        joined = block.replace("\\\n", " ")
        for line in joined.splitlines():
            if line.strip().startswith(prefix):
                return shlex.split(line.split("#")[0])[1:]
    raise AssertionError(f"README has no bash command starting with {prefix!r}")


@pytest.fixture(scope="module")
def openscene(tmp_path_factory):
    """(root, folder with the two annotation files) for the InstructScene block. One sim scene: its rows (one
    log per feasible intent) are all the block's build needs, and export, annotation and build scale with it."""
    root = tmp_path_factory.mktemp("openscene")
    assert cli_main(["sim", "export-navsim", "--out", str(root), "--split", "navtrain", "--num-scenes", "1",
                     "--image-size", "64x36"]) == 0
    work = tmp_path_factory.mktemp("annotations")
    argv = command("vega-hf annotate rule-based")
    argv = [str(root) if a == "$OPENSCENE_DATA_ROOT" else str(work / a) if a.endswith(".jsonl") else a for a in argv]
    assert cli_main(argv + ["--no-progress"]) == 0
    from vega_hf.data.annotations import AnnotationRecord, AnnotationWriter, read_annotations

    writer = AnnotationWriter(work / "navtrain_vlm.jsonl")
    for token in read_annotations(work / "navtrain_rule.jsonl"):
        writer.write(AnnotationRecord(token=token, instructions={"vlm": "Keep to your lane and drive on."}))
    writer.close()
    return root, work


def test_readme_python_blocks_run_as_written(openscene, monkeypatch, capsys):
    root, work = openscene
    code = blocks("python")
    assert len(code) >= 5, "the README's Python blocks were not found"
    fill = {EMBEDDED: str(embedded_pipeline_path()), "/data/openscene": str(root), "num_proc=8": "num_proc=None"}
    monkeypatch.chdir(work)
    namespace, printed_poses = {}, None
    for i, block in enumerate(code):
        for text, value in fill.items():
            block = block.replace(text, value)
        exec(compile(block, f"README.md python block {i}", "exec"), namespace)  # noqa: S102
        if "the --past-poses below" in block:  # the block that writes the frames for the command line
            printed_poses = namespace["scene"].history_poses
            out = namespace["out"]  # the planning block's output
    assert out.trajectories.shape == (1, 6, 8, 3) and np.isfinite(out.trajectories).all()
    assert out.future_images.shape[0] == 1 and 0 <= int(out.selected_index[0]) < 6
    assert len(namespace["train"]) > 0  # the InstructScene block built the dataset
    # The command line on the files the blocks wrote, with the README's --past-poses numbers.
    argv = [str(embedded_pipeline_path()) if a == EMBEDDED else a for a in command("vega-hf plan --pipeline")]
    i = argv.index("--past-poses")
    poses = np.array([float(x) for x in argv[i + 1:i + 13]]).reshape(4, 3)
    np.testing.assert_allclose(poses, printed_poses, atol=0.006)  # the printed, rounded poses
    capsys.readouterr()
    assert cli_main(argv) == 0
    record = json.loads((work / "plan.json").read_text())
    assert np.asarray(record["trajectories"]).shape[1:] == (8, 3)
