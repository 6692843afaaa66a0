"""`import vega_hf` and `vega-hf --help` stay fast: neither imports torch or transformers (seconds each); the
model's Auto classes register when the model is imported. Commands run without --ray-address never import Ray,
and nothing but `vega-hf serve` imports gradio: tests/test_cli_quiet.py checks that after each command it runs.

One fresh interpreter (this test process has imported torch already) checks the help stage, then the Auto
classes (which import transformers, so they come last); each stage prints one line, "STAGE ok" or its error."""

import subprocess
import sys
import textwrap

import pytest

HEAVY = ("torch", "transformers", "ray", "gradio")

PROBE = textwrap.dedent("""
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

    def auto_stage():
        import vega_hf
        assert "torch" not in sys.modules and "transformers" not in sys.modules
        from transformers import AutoConfig, AutoModel
        from vega_hf import VegaConfig, VegaModel
        assert AutoConfig.for_model("vega").__class__ is VegaConfig
        assert AutoModel.from_config(VegaConfig.tiny()).__class__ is VegaModel

    for name, stage in (("help", help_stage), ("auto", auto_stage)):
        try:
            stage()
            print(name, "ok")
        except Exception as exc:
            print(name, repr(exc))
""").format(heavy=HEAVY)


@pytest.fixture(scope="module")
def probe() -> dict[str, str]:
    """Stage name -> "ok" or its error, from one run of PROBE."""
    result = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120,
                            check=False)
    assert result.returncode == 0, result.stderr[-3000:]
    return dict(line.split(" ", 1) for line in result.stdout.splitlines())


def test_import_and_help_load_neither_torch_nor_transformers(probe):
    assert probe["help"] == "ok"


def test_import_is_lazy_and_auto_classes_register_when_the_model_is_imported(probe):
    assert probe["auto"] == "ok"
