"""`import vega_hf` and `vega-hf --help` stay fast: neither imports torch or transformers (seconds each); the
model's Auto classes register when the model is imported; `--verbose` brings the libraries' bars back. Commands
run without --ray-address never import Ray, and nothing but `vega-hf serve` imports gradio:
tests/test_cli_quiet.py checks that after each command it runs.

One fresh interpreter (this test process has imported torch already) runs, in turn: the help stage (which loads
numpy and the standard library only, so the command after it starts as in a user's fresh process), then
``python -m vega_hf --verbose evaluate`` as tests/test_cli_quiet.py runs its commands (huggingface_hub reads its
bar switch once, at import: this needs an interpreter where no quiet command ran), then the Auto classes stage
(the evaluate run imported the model through the pipeline folder). Each stage writes one line, "STAGE ok" or its
error. Sharing the interpreter pays the imports of torch, transformers and diffusers once instead of twice."""

import textwrap

import pytest
from test_cli_quiet import _evaluate, vega_hf

HEAVY = ("torch", "transformers", "ray", "gradio")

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
""")

AUTO_STAGE = textwrap.dedent("""
    def auto_stage():
        from transformers import AutoConfig, AutoModel
        from vega_hf import VegaConfig, VegaModel
        assert AutoConfig.for_model("vega").__class__ is VegaConfig
        assert AutoModel.from_config(VegaConfig.tiny()).__class__ is VegaModel
""")

# Runs one stage's function and appends its line to the results file.
RECORD = textwrap.dedent("""
    try:
        {name}_stage()
        line = "{name} ok"
    except Exception as exc:
        line = "{name} " + repr(exc)
    with open({results!r}, "a") as file:
        print(line, file=file)
""")


@pytest.fixture(scope="module")
def probe(tmp_path_factory) -> dict[str, str]:
    """Stage name ("help", "verbose", "auto") -> "ok" or its error for the probe stages; the verbose run's
    (stdout, stderr, NEVER_IMPORTED modules loaded by then) under "verbose"."""
    from vega_hf.commands import cli

    work = tmp_path_factory.mktemp("startup")
    # The evaluate run's input (a 1 + 1 scene sim build), made in this process: its output is not under test here
    # (tests/test_cli_quiet.py runs the same build in its fresh interpreter).
    assert cli.main(["sim", "build", "--config", "tiny", "--num-train", "1", "--num-test", "1", "--out",
                     str(work / "sim"), "--cache-dir", str(work / "cache")]) == 0
    results = work / "stages.txt"
    before = HELP_STAGE.format(heavy=HEAVY) + RECORD.format(name="help", results=str(results))
    after = AUTO_STAGE + RECORD.format(name="auto", results=str(results))
    [verbose] = vega_hf([(["--verbose", *_evaluate(work, "eval_verbose")], False)], cwd=work, tag="verbose",
                        before=before, after=after)
    stages = dict(line.split(" ", 1) for line in results.read_text().splitlines())
    return {**stages, "verbose": verbose}


def test_import_and_help_load_neither_torch_nor_transformers(probe):
    assert probe["help"] == "ok"


def test_import_is_lazy_and_auto_classes_register_when_the_model_is_imported(probe):
    # Lazy: the help stage checked that `import vega_hf` loads neither torch nor transformers.
    assert probe["help"] == "ok" and probe["auto"] == "ok"


def test_verbose_brings_the_library_bars_back(probe):
    _, err, loaded = probe["verbose"]
    assert "Loading pipeline components" in err and "Loading weights" in err
    assert "it/s]" in err or "s/it]" in err  # the per-step denoising bar
    assert not loaded
