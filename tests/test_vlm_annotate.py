"""The two-stage VLM annotator end to end with a tiny random Qwen2.5-VL built offline."""

import json
from collections import Counter

import numpy as np
import pytest
import yaml
from PIL import Image

from test_navsim_reader import SPLIT, build_log
from vega_hf.data.annotations import annotated_tokens, read_annotations
from vega_hf.data.navsim import NavsimReader
from vega_hf.data.vlm_annotate import (
    PROMPTS_DIR, VLM_CAMERA_FRAMES, VLMAnnotator, VLMScene, annotate_scenes, clean_instruction, load_prompts,
    load_vlm, motion_hints,
)
from vega_hf.data.instructions import classify_trajectory

SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>",
           "<|video_pad|>"]
CHAT_TEMPLATE = (
    "{% for m in messages %}<|im_start|>{{ m['role'] }}\n{% if m['content'] is string %}{{ m['content'] }}"
    "{% else %}{% for c in m['content'] %}{% if c['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif c['type'] == 'text' %}{{ c['text'] }}{% endif %}{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}")
IMAGE_SIZE = (56, 28)


def save_tiny_qwen2_5_vl(path):
    """A random Qwen2.5-VL folder laid out like a hub checkpoint (config, safetensors, tokenizer, processor)."""
    from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    from vega_hf.data.vlm_annotate import _image_only_processor_class

    bpe = Tokenizer(models.BPE())
    bpe.normalizer, bpe.decoder = normalizers.NFC(), decoders.ByteLevel()
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    corpus = [load_prompts().stage2_instruction, "Turn left and slow down for the pedestrian at the crossing."] * 5
    bpe.train_from_iterator(corpus, trainers.BpeTrainer(vocab_size=400, special_tokens=SPECIAL,
                                                        initial_alphabet=pre_tokenizers.ByteLevel.alphabet()))
    tok = PreTrainedTokenizerFast(tokenizer_object=bpe, eos_token="<|im_end|>", pad_token="<|endoftext|>")
    tok.chat_template = CHAT_TEMPLATE
    ids = {t: tok.convert_tokens_to_ids(t) for t in SPECIAL}
    cfg = Qwen2_5_VLConfig(
        text_config=dict(vocab_size=len(tok), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, num_key_value_heads=1, max_position_embeddings=1024,
                         rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [2, 3, 3]},
                         eos_token_id=ids["<|im_end|>"], pad_token_id=ids["<|endoftext|>"],
                         bos_token_id=ids["<|endoftext|>"]),
        vision_config=dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=32,
                           patch_size=14, spatial_merge_size=2, temporal_patch_size=2, fullatt_block_indexes=[0],
                           window_size=56),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"])
    model = Qwen2_5_VLForConditionalGeneration(cfg).eval()
    model.generation_config.eos_token_id = ids["<|im_end|>"]
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    model.save_pretrained(path)
    processor = _image_only_processor_class()(
        image_processor=Qwen2VLImageProcessorPil(min_pixels=28 * 28, max_pixels=56 * 56), tokenizer=tok,
        chat_template=CHAT_TEMPLATE)
    processor.save_pretrained(path)
    # Name the real processor class, as a hub folder does; loading must cope without torchvision.
    for name in ("processor_config.json", "tokenizer_config.json"):
        cfg_path = path / name
        data = json.loads(cfg_path.read_text())
        data["processor_class"] = "Qwen2_5_VLProcessor"
        cfg_path.write_text(json.dumps(data))
    return path


@pytest.fixture(scope="module")
def tiny_vlm(tmp_path_factory):
    return save_tiny_qwen2_5_vl(tmp_path_factory.mktemp("tiny_qwen2_5_vl"))


@pytest.fixture(scope="module")
def fast_prompts(tmp_path_factory):
    data = yaml.safe_load((PROMPTS_DIR / "vlm_v1.yaml").read_text())
    data["version"] = "vlm_v1-test"
    data["generation"] = {"stage1_max_new_tokens": 6, "stage2_max_new_tokens": 5, "do_sample": False}
    path = tmp_path_factory.mktemp("prompts") / "fast.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


@pytest.fixture(scope="module")
def navsim_tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("navsim")
    build_log(root, "log_a", n=17, seed=1)  # 4 scenes
    build_log(root, "log_b", n=19, seed=2)  # 6 scenes
    return root


def _scenes(root):
    return [VLMScene.from_navsim(s) for s in NavsimReader(root, SPLIT, camera_frames=VLM_CAMERA_FRAMES)]


def test_prompts_are_versioned_and_complete():
    p = load_prompts("vlm_v1")
    assert p.version == "vlm_v1"
    for text in (p.stage1_scene, p.stage1_behaviour, p.stage2_instruction):
        text.format(num_history=4, num_future=10, frame_rate=2, future_seconds=5.0, scene="s", behaviour="b", hints="h")
    assert "{hints}" in p.stage2_instruction and "{scene}" in p.stage2_instruction
    with pytest.raises(ValueError, match="bundled version"):
        load_prompts("vlm_v999")
    assert clean_instruction('\n  Instruction: "Turn left now."\nextra') == "Turn left now."
    labels = classify_trajectory(np.c_[np.arange(-3, 11) * 4.0, np.zeros(14), np.zeros(14)])
    assert motion_hints(labels).startswith("the car keeps its speed (from 8.0 to 8.0 m/s), goes straight")


def test_two_stage_conversations(navsim_tree, monkeypatch):
    """Stage 1 shows 4 then 10 more frames in one conversation; stage 2 gets the answers and the hints, which
    (like the stored labels) are read off the 4 s a plan covers: history + 8 future poses, not all 10."""
    import vega_hf.data.vlm_annotate as vlm

    calls, shapes = [], []
    monkeypatch.setattr(vlm, "classify_trajectory",
                        lambda poses, velocity=None: shapes.append(np.shape(poses)) or classify_trajectory(poses, velocity))

    class Recorder(VLMAnnotator):
        def generate(self, conversations, images, max_new_tokens):
            calls.append((conversations, images, max_new_tokens))
            return [f"answer{len(calls)}-{i}" for i in range(len(conversations))]

    ann = Recorder(None, None, model_id="stub", image_size=IMAGE_SIZE)
    scenes = _scenes(navsim_tree)[:2]
    records = ann.annotate_batch(scenes)
    (c1, i1, n1), (c2, i2, n2), (c3, i3, n3) = calls
    assert [len(x) for x in i1] == [4, 4] and [len(x) for x in i2] == [14, 14] and [len(x) for x in i3] == [4, 4]
    assert i1[0][0].size == IMAGE_SIZE and (n1, n2, n3) == (256, 256, 48)
    assert c2[0][:2] == c1[0] and c2[0][2]["content"][0]["text"] == "answer1-0"  # turn 2 continues turn 1
    assert sum(c["type"] == "image" for c in c2[0][3]["content"]) == 10
    stage2_text = c3[1][1]["content"][-1]["text"]
    assert "answer1-1" in stage2_text and "answer2-1" in stage2_text
    assert shapes == [(12, 3), (12, 3)]
    assert motion_hints(classify_trajectory(scenes[1].poses[:12], scenes[1].velocity)) in stage2_text
    assert [r.instructions["vlm"] for r in records] == ["answer3-0", "answer3-1"]
    assert records[0].prompt_version == "vlm_v1" and records[0].model_id == "stub"
    assert records[0].labels == classify_trajectory(scenes[0].poses[:12], scenes[0].velocity).as_dict()


def test_loads_without_torchvision_and_batches_like_single(tiny_vlm, navsim_tree, fast_prompts):
    model, processor = load_vlm(str(tiny_vlm))
    assert processor.image_processor is not None and type(model).__name__ == "Qwen2_5_VLForConditionalGeneration"
    ann = VLMAnnotator(model, processor, model_id=str(tiny_vlm), prompts=fast_prompts, image_size=IMAGE_SIZE)
    scenes = _scenes(navsim_tree)[:3]
    batched = ann.annotate_batch(scenes)
    single = [ann.annotate_batch([s])[0] for s in scenes]
    # Left padding and greedy decoding: a scene's answers do not depend on its batch mates.
    assert [r.extra for r in batched] == [r.extra for r in single]
    assert all(r.prompt_version == "vlm_v1-test" for r in batched)


def test_interrupted_run_resumes_with_every_token_once(tiny_vlm, navsim_tree, fast_prompts, tmp_path):
    model, processor = load_vlm(str(tiny_vlm))
    ann = VLMAnnotator(model, processor, model_id=str(tiny_vlm), prompts=fast_prompts, image_size=IMAGE_SIZE)
    out = tmp_path / "vlm.jsonl"
    expected = [s.token for s in _scenes(navsim_tree)]
    assert len(expected) == 10

    class Interrupt(Exception):
        pass

    def stop_after_two(i, records):
        if i == 1:
            raise Interrupt

    with pytest.raises(Interrupt):
        annotate_scenes(_scenes(navsim_tree), out, ann, batch_size=3, on_batch_end=stop_after_two, progress=False)
    assert annotated_tokens(out) == expected[:6]
    # A crash in the middle of a line: the partial line is neither counted as done nor kept.
    with open(out, "ab") as f:
        f.write(b'{"v":1,"token":"' + expected[6].encode() + b'","instr')
    counts = annotate_scenes(_scenes(navsim_tree), out, ann, batch_size=3, progress=False)
    assert counts["skipped_existing"] == 6 and counts["annotated"] == 4
    tokens = annotated_tokens(out)
    assert sorted(tokens) == sorted(expected) and max(Counter(tokens).values()) == 1
    # A third run has nothing to do.
    assert annotate_scenes(_scenes(navsim_tree), out, ann, batch_size=3, progress=False)["annotated"] == 0
    records = read_annotations(out)
    for r in records.values():
        assert r.model_id == str(tiny_vlm) and r.prompt_version == "vlm_v1-test"
        assert r.annotator["name"] == "vlm_two_stage" and set(r.extra) >= {"scene", "behaviour", "hints"}


def test_cli_vlm_end_to_end(tiny_vlm, navsim_tree, fast_prompts, tmp_path):
    from vega_hf.commands.cli import main

    out = tmp_path / "cli.jsonl"
    argv = ["annotate", "vlm", "--navsim-root", str(navsim_tree), "--split", "mini", "--out", str(out),
            "--model", str(tiny_vlm), "--prompts", fast_prompts, "--batch-size", "4", "--image-size", "56x28",
            "--max-scenes", "5", "--no-progress"]
    assert main(argv) == 0
    assert len(annotated_tokens(out)) == 5
    assert main(argv[:-3] + ["--no-progress"]) == 0  # resume to the full split
    assert sorted(annotated_tokens(out)) == sorted(s.token for s in _scenes(navsim_tree))
    assert main(argv[:-1] + ["--image-size", "big"]) == 2


def test_scene_without_future_frames_is_refused(navsim_tree):
    (scene, *_) = list(NavsimReader(navsim_tree, SPLIT))
    scene.image_paths[13] = None
    with pytest.raises(ValueError, match="camera_frames=range"):
        VLMScene.from_navsim(scene)
    img = Image.new("RGB", (8, 8))
    ann = VLMAnnotator(None, None, model_id="x", image_size=IMAGE_SIZE)
    with pytest.raises(ValueError, match="14 frames"):
        ann.annotate_batch([VLMScene("t", [img] * 3, scene.poses)])
