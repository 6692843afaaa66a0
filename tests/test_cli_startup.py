"""`import vega_hf` and `vega-hf --help` stay fast: neither imports torch or transformers (seconds each); commands
run without --ray-address never import Ray, and nothing but `vega-hf serve` imports gradio."""

import subprocess
import sys
import textwrap

HEAVY = ("torch", "transformers", "ray", "gradio")

# Runs in a fresh interpreter: this test process has imported torch already.
PROBE = textwrap.dedent("""
    import contextlib, io, runpy, sys

    HEAVY = {heavy!r}

    def heavy_loaded(stage):
        loaded = [m for m in HEAVY if m in sys.modules]
        assert not loaded, f"{{stage}} imported {{loaded}}"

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
    print("ok")
""").format(heavy=HEAVY)


def test_import_and_help_load_neither_torch_nor_transformers():
    result = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120,
                            check=False)
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr


# A whole command run in one process (rule-based annotation of a small tree, then evaluate on the baselines):
# torch is loaded, Ray and gradio are not.
RUN_PROBE = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    from test_navsim_reader import SPLIT, build_log
    from vega_hf.commands.cli import main
    root = {root!r}
    build_log(__import__("pathlib").Path(root), "log_a", n=16, seed=1)
    assert main(["annotate", "rule-based", "--navsim-root", root, "--split", SPLIT, "--out", root + "/a.jsonl",
                 "--no-progress"]) == 0
    assert main(["evaluate", "--dataset", "sim", "--sim-config", "tiny", "--max-examples", "2", "--baselines",
                 "expert", "--output", root + "/eval", "--no-progress"]) == 0
    loaded = [m for m in ("ray", "gradio") if m in sys.modules]
    assert not loaded, loaded
    print("ok")
""")


def test_commands_without_ray_address_never_import_ray(tmp_path):
    from pathlib import Path

    probe = RUN_PROBE.format(tests=str(Path(__file__).parent), root=str(tmp_path))
    env = {**__import__("os").environ, "HF_DATASETS_CACHE": str(tmp_path / "hf"), "VEGA_HF_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300, check=False,
                            env=env)
    assert result.returncode == 0 and result.stdout.strip().endswith("ok"), result.stderr[-2000:]
