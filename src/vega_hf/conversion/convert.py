"""End-to-end conversion of a release folder into a VegaPipeline folder, streaming the model tensors.

Output folder (diffusers pipeline layout)::

    OUT/model_index.json      components -> (library, class)
    OUT/model/                VegaConfig config.json + sharded safetensors + model.safetensors.index.json
    OUT/vae/                  diffusers AutoencoderKL (FLUX), converted from ae.safetensors
    OUT/scheduler/            the pipeline's flow-matching scheduler config
    OUT/tokenizer/            the Qwen2 tokenizer with <|action_start|> / <|action_end|>
    OUT/conversion.json       provenance: source files, layout, fresh / dropped tensors, table deviations, and
                              the list of files written (what marks OUT as replaceable by --overwrite)

The folder is built beside OUT and moved into place whole (:mod:`.output` says what a conversion may
delete). Every release tensor is checked on the way: NaN / infinite values are refused, naming the tensor,
unless ``allow_non_finite``.

Fresh tensors (BAGEL has no act expert) follow the core model's ``_init_weights``: Linear weights
normal(0, ``initializer_range`` = 0.02), biases zero, RMSNorm weights one, the 1-D sin-cos action position
table computed; drawn from ``torch.Generator().manual_seed(seed)`` in state-dict order (reproducible).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from ..models.vega.embeddings import VegaPositionTable
from ..models.vega.modeling_vega import VegaModel
from ..utils.io import write_json_atomic
from .checkpoint import LiveBytes, SafetensorsReader, ShardedWriter, check_finite, weight_files
from .keys import Plan, apply_transform, build_plan
from .output import RECORD, atomic_directory, list_files
from .pipeline_folder import write_pipeline_files
from .release import build_config, find_release_files, llm_fields, read_json
from .tokenizer import add_action_tokens, load_release_tokenizer
from .vae import bfl_vae_config, convert_flux_vae

logger = logging.getLogger(__name__)
DTYPES = {"bf16": torch.bfloat16, "bfloat16": torch.bfloat16, "fp16": torch.float16, "float16": torch.float16,
          "fp32": torch.float32, "float32": torch.float32}
# A copied sin-cos table deviating more than this from VegaModel's own table means a convention mismatch
# (bf16 storage alone gives < 4e-3 on values in [-1, 1]).
TABLE_TOLERANCE = 1e-2


@dataclass
class ConversionResult:
    """What a conversion wrote. ``peak_live_bytes``: peak bytes of tensors held by the converter at once."""

    out: Path
    config: object
    plan: Plan
    shard_files: list[Path] = field(default_factory=list)
    table_deviation: dict[str, float] = field(default_factory=dict)
    peak_live_bytes: int = 0
    total_bytes: int = 0


def resolve_dtype(dtype) -> torch.dtype | None:
    """``None`` / ``"keep"`` -> None (keep the release dtype); names such as ``"bf16"`` or a torch dtype."""
    if dtype is None or dtype == "keep" or isinstance(dtype, torch.dtype):
        return None if dtype == "keep" else dtype
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be 'keep' or one of {sorted(DTYPES)}, got {dtype!r}")
    return DTYPES[dtype]


def fresh_tensor(model: VegaModel, name: str, shape, generator: torch.Generator) -> torch.Tensor:
    """A documented fresh value for a model tensor the release lacks (float32, CPU)."""
    module_name, _, leaf = name.rpartition(".")
    module = model.get_submodule(module_name)
    if isinstance(module, VegaPositionTable):
        return module.compute_table()
    if isinstance(module, nn.Linear) and leaf == "weight":
        return torch.randn(shape, generator=generator) * model.config.initializer_range
    if isinstance(module, nn.Linear) and leaf == "bias":
        return torch.zeros(shape)
    if "RMSNorm" in type(module).__name__ and leaf == "weight":
        return torch.ones(shape)
    raise ValueError(f"no documented fresh initialisation for {name} ({type(module).__name__})")


def _check_paths(files, out: Path) -> None:
    """``--out`` is replaced as a whole (with ``--overwrite``): it must not be ``--src``, lie inside it, or
    contain it or any input file (an absolute ``--weights``, the shards of an index)."""
    src, out = files.root.resolve(), Path(out).resolve()
    if out == src or src in out.parents:
        raise ValueError(f"--out {out} must not be --src or inside it")
    if out in src.parents:
        raise ValueError(f"--out {out} contains --src {src}: replacing --out would delete the release; choose "
                         "an --out outside it")
    inputs = [files.vae, files.llm_config, files.vit_config, files.weights, *weight_files(files.weights)]
    for path in inputs:
        if out in Path(path).resolve().parents:
            raise ValueError(f"--out {out} contains the input file {path}: choose an --out outside it")


def convert_release(src, out, layout: str, *, weights: str | None = None, dtype=None,
                    max_shard_size: int | str = "2GB", act_sizes: tuple[int, int] | None = None,
                    overrides: dict | None = None, seed: int = 0, overwrite: bool = False,
                    allow_non_finite: bool = False, meter: LiveBytes | None = None) -> ConversionResult:
    """Convert a BAGEL-7B-MoT (``layout="bagel"``) or Vega release (``"vega"``) folder into ``out``.

    Reads only headers until every check passed (config, one-to-one key plan, tokenizer ids); then streams
    tensor by tensor (one in memory at a time) into shards of at most ``max_shard_size`` inside a temporary
    folder that becomes ``out`` at the end. ``dtype``: output dtype (default: the release's, bf16 for BAGEL).
    ``overwrite``: replace an existing ``out`` that an earlier conversion wrote (nothing else is replaced).
    ``allow_non_finite``: convert NaN / infinite tensors with a warning instead of refusing them.
    ``meter`` counts live tensor bytes.
    """
    files = find_release_files(src, weights)
    _check_paths(files, Path(out))
    out_dtype = resolve_dtype(dtype)
    meter = meter or LiveBytes()
    tokenizer = load_release_tokenizer(files.root)
    llm, vit = read_json(files.llm_config), read_json(files.vit_config)
    with SafetensorsReader.from_path(files.vae) as vae_reader:
        vae_config = bfl_vae_config(vae_reader.shapes())
    token_ids = add_action_tokens(tokenizer, llm_fields(llm)["vocab_size"])  # (llm_fields checks the JSON)
    with SafetensorsReader.from_path(files.weights, meter) as reader:
        shapes = reader.shapes()
        config = build_config(llm, vit, shapes, vae_config, token_ids, layout, act_sizes, overrides)
        with torch.device("meta"):
            model = VegaModel(config)
        target = {k: tuple(v.shape) for k, v in model.state_dict().items()}
        plan = build_plan(shapes, target, layout, config.vision_config.num_hidden_layers)
        if out_dtype is None:
            out_dtype = reader.dtype(plan.renames["embed_tokens.weight"].source)
        config.dtype = out_dtype
        config.architectures = [VegaModel.__name__]
        logger.info("%d tensors mapped, %d fresh, %d dropped", len(plan.renames), len(plan.fresh), len(plan.dropped))
        with atomic_directory(out, overwrite) as tmp:
            model_dir = tmp / "model"
            model_dir.mkdir()
            config.save_pretrained(model_dir)
            writer = ShardedWriter(model_dir, [(k, s, out_dtype) for k, s in target.items()], max_shard_size)
            result = ConversionResult(out=Path(out).resolve(), config=config, plan=plan, total_bytes=writer.total_size)
            try:
                _stream_model(reader, writer, model, target, plan, out_dtype, seed, meter, result,
                              allow_non_finite)
            except BaseException:
                writer.abort()
                raise
            result.shard_files = writer.close()
            convert_flux_vae(files.vae, tmp / "vae", allow_non_finite=allow_non_finite)
            write_pipeline_files(tmp, config, tokenizer)
            record = _provenance(files, layout, plan, result, seed, out_dtype)
            write_json_atomic(tmp / RECORD, {**record, "files": list_files(tmp)})  # last: it marks a whole output
        result.peak_live_bytes = meter.peak
    for name, dev in result.table_deviation.items():
        if dev > TABLE_TOLERANCE:
            logger.warning("%s differs from VegaModel's sin-cos table by %.3g (> %g): check the conventions "
                           "of architecture.md §3; the release's table was kept", name, dev, TABLE_TOLERANCE)
    return result


def _stream_model(reader, writer, model, target, plan: Plan, dtype, seed: int, meter: LiveBytes,
                  result: ConversionResult, allow_non_finite: bool = False) -> None:
    """Write every model tensor in state-dict order: renamed from the release (checked finite), or fresh."""
    generator = torch.Generator().manual_seed(seed)
    for name, shape in target.items():
        module = model.get_submodule(name.rpartition(".")[0])
        if name in plan.renames:
            rename = plan.renames[name]
            source, file = reader.get(rename.source), reader.file_of(rename.source).name
            found = check_finite(source, rename.source, file, allow_non_finite)
            tensor = apply_transform(rename, source, shape).to(dtype)
            if tensor.dtype != source.dtype and not found:  # a narrower dtype (fp16) can overflow to inf
                check_finite(tensor, rename.source, file, allow_non_finite, when=f" after the cast to {dtype}")
            del source
            if isinstance(module, VegaPositionTable):  # a copied sin-cos table: check the conventions agree
                result.table_deviation[name] = float((tensor.float() - module.compute_table()).abs().max())
        else:
            tensor = fresh_tensor(model, name, shape, generator).to(dtype)
        writer.add(name, meter.track(tensor))
        del tensor


def _provenance(files, layout, plan: Plan, result: ConversionResult, seed: int, dtype) -> dict:
    return {
        "layout": layout, "source": {k: str(getattr(files, k)) for k in ("root", "weights", "vae")},
        "dtype": str(dtype).replace("torch.", ""), "seed": seed, "mapped": len(plan.renames),
        "fresh": plan.fresh, "fresh_init": "Linear weight normal(0, initializer_range), bias 0, RMSNorm 1, "
                                          "sin-cos tables computed",
        "dropped": {d.source: d.reason for d in plan.dropped}, "table_max_abs_deviation": result.table_deviation,
    }
