"""`import vega_hf` and `vega-hf --help` stay fast: neither imports torch or transformers (seconds each)."""

import subprocess
import sys
import textwrap

HEAVY = ("torch", "transformers")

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
    for argv in (["--help"], ["plan", "--help"], []):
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
