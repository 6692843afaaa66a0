"""`import vega_hf` and `vega-hf --help` stay fast: neither imports torch or transformers (seconds each);
`--verbose` brings the libraries' bars back. Commands run without --ray-address never import Ray, and nothing
but `vega-hf serve` imports gradio: tests/test_cli_quiet.py checks that after each command it runs (and, in its
interpreter, that the model's Auto classes register when the model is imported).

The help stage needs an interpreter of its own (this test process has imported torch already), but a light one:
it loads numpy and the standard library only (~0.3 s of CPU). The ``--verbose`` run needs no fresh interpreter,
only libraries that were imported without their bar switches set: it runs in a fork of this process (which has
imported torch, transformers and diffusers already: ~10 s of CPU saved against a fresh interpreter), after a
quiet ``sim build`` in the same child has switched every bar off, as an in-process caller's quiet command would.
"""

import multiprocessing
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from test_cli_quiet import NEVER_IMPORTED, _env, _evaluate, run_cli

HEAVY = ("torch", "transformers", "ray", "gradio")

# Prints "help ok", or the first failure.
HELP_STAGE = textwrap.dedent("""
    import contextlib, io, runpy, sys

    HEAVY = {heavy!r}

    def heavy_loaded(stage):
        loaded = [m for m in HEAVY if m in sys.modules]
        assert not loaded, f"{{stage}} imported {{loaded}}"

    def help_stage():
        import vega_hf
        heavy_loaded("import vega_hf")
        from vega_hf.commands import cli
        for argv in (["--help"], ["plan", "--help"], ["serve", "--help"], ["instructscene", "build", "--help"], []):
            parser = cli.build_parser(cli.selected_command(argv))
            with contextlib.redirect_stdout(io.StringIO()):
                try:
                    parser.parse_args(argv)
                except SystemExit:
                    pass
                parser.format_help()
            heavy_loaded(f"the parser for {{argv}}")
        sys.argv = ["vega-hf", "--help"]
        with contextlib.redirect_stdout(io.StringIO()) as out:
            try:
                runpy.run_module("vega_hf", run_name="__main__")
            except SystemExit as exc:
                assert exc.code == 0, exc.code
        assert "--threads" in out.getvalue()
        heavy_loaded("python -m vega_hf --help")

    try:
        help_stage()
        print("help ok")
    except Exception as exc:
        print("help " + repr(exc))
""").format(heavy=HEAVY)


def test_import_and_help_load_neither_torch_nor_transformers(tmp_path):
    proc = subprocess.run([sys.executable, "-c", HELP_STAGE], cwd=tmp_path, env=_env(), capture_output=True,
                          text=True, timeout=120, check=False)
    assert proc.returncode == 0 and proc.stdout.strip() == "help ok", (proc.stdout, proc.stderr[-3000:])


def _verbose_child(work: str) -> None:
    """In a fork: a quiet ``sim build``, then ``--verbose evaluate`` of its test split; exits with the first
    failing command's status. Writes what --verbose must have undone to ``work/verbose.report``."""
    import datasets.config
    import huggingface_hub.constants

    # The environment of tests/test_cli_quiet.py's fresh interpreters (no HF_*_DISABLE_* variable, no
    # TQDM_DISABLE), and the libraries' values for it: huggingface_hub and datasets read their bar switches at
    # import, in this process perhaps from a user's environment that set them.
    env = _env()
    os.environ.clear()
    os.environ.update(env)
    huggingface_hub.constants.HF_HUB_DISABLE_PROGRESS_BARS = None
    datasets.config.HF_DATASETS_DISABLE_PROGRESS_BARS = None
    # The CLI's own modules are imported afresh (an import-time switch in them would act as in a user's run),
    # and ray and gradio (which only `serve` or a command given --ray-address may import; this process may have
    # imported them for other tests) are forgotten, so that a command importing them shows in sys.modules again.
    for name in list(sys.modules):
        if name.startswith("vega_hf.commands") or name.partition(".")[0] in NEVER_IMPORTED:
            del sys.modules[name]
    build = ["sim", "build", "--config", "tiny", "--num-train", "1", "--num-test", "1", "--out", "sim",
             "--cache-dir", "cache"]
    os.chdir(work)
    code = run_cli(build, "build.out", "build.log", rebind=True)
    if code:
        os._exit(10 + code)
    code = run_cli(["--verbose", *_evaluate(Path(work), "eval_verbose")], "verbose.out", "verbose.log",
                   rebind=True)
    with open("verbose.report", "w") as file:
        print(repr({"loaded": [m for m in NEVER_IMPORTED if m in sys.modules],
                    "env": {k: os.environ.get(k) for k in ("HF_HUB_DISABLE_PROGRESS_BARS",
                                                           "HF_DATASETS_DISABLE_PROGRESS_BARS")}}), file=file)
    os._exit(20 + code if code else 0)


def test_verbose_brings_the_library_bars_back(tmp_path):
    import ast

    child = multiprocessing.get_context("fork").Process(target=_verbose_child, args=(str(tmp_path),))
    child.start()
    child.join(300)
    if child.is_alive():
        child.kill()
        child.join()
    logs = {name: (tmp_path / name).read_text(errors="replace")[-3000:] if (tmp_path / name).exists() else None
            for name in ("build.log", "verbose.log")}
    assert child.exitcode == 0, (child.exitcode, logs)
    err = (tmp_path / "verbose.log").read_text(errors="replace")
    assert "Loading pipeline components" in err and "Loading weights" in err
    assert "it/s]" in err or "s/it]" in err  # the per-step denoising bar
    report = ast.literal_eval((tmp_path / "verbose.report").read_text())
    assert not report["loaded"]  # neither ray nor gradio
    # The quiet build set them to "1"; --verbose removed them, so the processes a command starts show bars too.
    assert report["env"] == {"HF_HUB_DISABLE_PROGRESS_BARS": None, "HF_DATASETS_DISABLE_PROGRESS_BARS": None}
