"""The Hub side: committed cards parse with huggingface_hub and carry model-index results; push_to_hub uploads
our folder format with its card (HfApi's calls replaced, nothing leaves the process); a pushed folder,
downloaded into a hub cache by huggingface_hub's own ``snapshot_download``, loads by repo id with
HF_HUB_OFFLINE=1 and plans bit-identically to the folder.

The cache is filled by ``snapshot_download`` talking to an in-process fake Hub: ``huggingface_hub``'s HTTP
client factory (``set_client_factory``) gets an ``httpx`` ``MockTransport`` that answers the three kinds of
request it makes (revision info, tree listing, file resolve) from the uploaded folder. The cache layout
(blobs, snapshots, refs) is therefore written by the library itself.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vega_hf.commands.demo import embedded_pipeline_path
from vega_hf.training.cards import render_model_card, write_model_card
from vega_hf.utils.hub import check_card

ROOT = Path(__file__).resolve().parents[1]
ASSET = embedded_pipeline_path()
CARD_INPUTS = ROOT / "model_cards" / "vega-sim.evaluations.json"
REPO = "org/vega-sim"
COMMIT = "0123456789abcdef0123456789abcdef01234567"


def metrics(meta: dict) -> dict:
    """{metric type: value} of a card's model-index (one results entry)."""
    (entry,) = meta["model-index"]
    (result,) = entry["results"]
    return {m["type"]: m["value"] for m in result["metrics"]}


# ------------------------------------------------------------------------------------------------------ cards

@pytest.mark.parametrize("card", [ROOT / "model_cards" / "vega-sim.md", ASSET / "README.md"], ids=lambda p: p.parent.name)
def test_committed_model_cards_parse_and_carry_the_evaluation(card):
    meta = check_card(card)
    assert meta["license"] == "apache-2.0" and meta["library_name"] == "vega-hf"
    assert meta["pipeline_tag"] == "robotics" and meta["datasets"] == ["instructscene-sim"] and "vega" in meta["tags"]
    # The figures of the card's own table (vega, planner N=9, InstructScene-Sim 1.1.0 test; model-index at 0.01
    # points).
    assert metrics(meta) == {"pdms": 90.02, "epdms": 89.94, "instruction_following": 95.5, "ade": 1.39, "fde": 3.28}
    text = card.read_text()
    assert "| vega | planner (N=9) | 789 | 97.7 | 97.2 | 99.4 | 99.5 | 87.4 | 95.4 | 94.9 | 94.2 | 92.1 | – | 90.0 | 89.9 |" in text
    assert "1 process, no distributed backend, full precision (fp32)" in text and "process(es)" not in text


def test_committed_model_cards_are_generated_from_run_info_and_summaries(tmp_path):
    out = write_model_card(ASSET / "run_info.json", tmp_path / "card.md", evaluations_file=CARD_INPUTS)
    assert out.read_text() == (ROOT / "model_cards" / "vega-sim.md").read_text() == (ASSET / "README.md").read_text()


@pytest.mark.parametrize("name", ["instructscene-sim.md", "instructscene.md"])
def test_committed_dataset_cards_have_front_matter(name):
    meta = check_card(ROOT / "model_cards" / name, kind="dataset")
    assert meta["license"] and meta["task_categories"] == ["robotics"] and meta["size_categories"]
    assert meta["configs"] and all(c["data_files"] for c in meta["configs"])


def test_committed_dataset_card_front_matter_is_generated():
    import importlib.util

    spec = importlib.util.spec_from_file_location("model_card_recipe", ROOT / "recipes" / "model_card.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    for name, card in recipe.committed_dataset_cards().items():
        assert check_card(ROOT / "model_cards" / name, kind="dataset") == card.data.to_dict(), name


def test_instructscene_build_card_names_its_shards(tmp_path):
    from vega_hf.commands.instructscene import write_card

    manifest = {"split": "test", "files": ["data/test-00000-of-00002.parquet", "data/test-00001-of-00002.parquet"],
                "totals": {"rows": 1234}}
    meta = check_card(write_card(tmp_path, manifest), kind="dataset")
    assert meta["license"] == "other" and meta["license_name"] == "nuplan" and meta["size_categories"] == ["1K<n<10K"]
    assert meta["configs"] == [{"config_name": "default",
                                "data_files": [{"split": "test", "path": "data/test-*.parquet"}]}]
    assert "1,234 examples in 2 Parquet shards" in (tmp_path / "README.md").read_text()


def test_check_card_refuses_a_card_without_metadata(tmp_path):
    (tmp_path / "a.md").write_text("# no front matter\n")
    with pytest.raises(ValueError, match="no YAML front matter"):
        check_card(tmp_path / "a.md")
    (tmp_path / "b.md").write_text("---\nlibrary_name: vega-hf\n---\n# no licence\n")
    with pytest.raises(ValueError, match="no license"):
        check_card(tmp_path / "b.md")
    bad = "---\nlicense: mit\nmodel-index:\n- name: x\n  results:\n  - task: {type: robotics}\n---\n"
    (tmp_path / "c.md").write_text(bad)  # a result without dataset / metrics: the library refuses it
    with pytest.raises(ValueError):
        check_card(tmp_path / "c.md")


def test_lora_run_card_says_lora_and_reads_the_hardware_plainly():
    info = json.loads((ASSET / "run_info.json").read_text())
    info["config"]["lora"].update(enabled=True, r=8, alpha=16)
    info["hardware"].update(num_processes=2, distributed_type="MULTI_CPU", mixed_precision="bf16")
    info["config"]["model"]["pretrained"] = "vega-hf/vega-7b"  # a Hub id: the card names it as base_model
    card = render_model_card(info)
    assert "- Fine-tuning: LoRA (peft), rank 8, alpha 16, dropout 0, on q_proj, k_proj" in card
    assert "of the act, gen expert(s)" in card and "`lora_adapter/`" in card
    assert "2 processes, DDP on CPU (gloo), bf16 mixed precision" in card
    meta = check_card_text(card)
    assert "lora" in meta["tags"] and "model-index" not in meta  # no evaluation given
    assert meta["base_model"] == "vega-hf/vega-7b"
    assert "LoRA" not in render_model_card(json.loads((ASSET / "run_info.json").read_text()))


def check_card_text(text: str) -> dict:
    from huggingface_hub import ModelCard

    return ModelCard(text, ignore_metadata_errors=False).data.to_dict()


# ---------------------------------------------------------------------------------------------- push / cache

@pytest.fixture
def uploads(monkeypatch, tmp_path):
    """Replace HfApi's create_repo / upload_folder: each upload's folder is copied to ``tmp/published/<repo>``."""
    from huggingface_hub import CommitInfo, HfApi, RepoUrl

    calls = []

    def create_repo(self, repo_id, **kwargs):  # the Hub puts a bare name under the token's user
        return RepoUrl(f"https://huggingface.co/{repo_id if '/' in repo_id else 'me/' + repo_id}")

    def upload_folder(self, *, repo_id, folder_path, **kwargs):
        dest = tmp_path / "published" / repo_id
        shutil.rmtree(dest, ignore_errors=True)
        shutil.copytree(folder_path, dest)
        calls.append({"repo_id": repo_id, "folder": dest, **kwargs})
        return CommitInfo(commit_url=f"https://huggingface.co/{repo_id}/commit/{COMMIT}", commit_message="",
                          commit_description="", oid=COMMIT)

    monkeypatch.setattr(HfApi, "create_repo", create_repo)
    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    return calls


def tree(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_pipeline_push_to_hub_uploads_our_folder_and_card(uploads, tmp_path):
    from vega_hf import VegaPipeline

    pipe = VegaPipeline.from_pretrained(str(ASSET))
    pipe.push_to_hub(REPO, commit_message="first")
    (call,) = uploads
    assert call["repo_id"] == REPO and call["commit_message"] == "first"
    pipe.save_pretrained(tmp_path / "saved")
    uploaded = tree(call["folder"])
    # Exactly save_pretrained's folder (portable model_index.json, loader shim) plus the folder's own card.
    assert uploaded.pop("README.md") == (ASSET / "README.md").read_bytes()
    assert uploaded == tree(tmp_path / "saved")
    index = json.loads(uploaded["model_index.json"])
    assert index["model"] == ["vega_hf", "VegaModel"] and index["_class_name"] == ["vega_pipeline", "VegaPipeline"]
    assert "vega_pipeline.py" in uploaded

    # save_pretrained(push_to_hub=True) goes the same way (diffusers' own would upload before the shim exists).
    pipe.save_pretrained(tmp_path / "vega-sim-2", push_to_hub=True, token="x")
    assert uploads[-1]["repo_id"] == "me/vega-sim-2" and "vega_pipeline.py" in tree(uploads[-1]["folder"])


def test_pipeline_without_a_card_gets_one_with_metadata(uploads, tmp_path):
    from vega_hf import VegaPipeline

    shutil.copytree(ASSET, tmp_path / "bare", ignore=shutil.ignore_patterns("README.md"))
    VegaPipeline.from_pretrained(str(tmp_path / "bare")).push_to_hub(REPO)
    meta = check_card(uploads[0]["folder"] / "README.md")
    assert meta["license"] == "apache-2.0" and meta["library_name"] == "vega-hf"


def test_push_run_uploads_the_exported_folder(uploads, tmp_path):
    from vega_hf.training.export import push_run

    push_run(ASSET, "org/run")
    assert tree(uploads[0]["folder"]) == tree(ASSET)
    shutil.copytree(ASSET, tmp_path / "nocard", ignore=shutil.ignore_patterns("README.md"))
    with pytest.raises(ValueError, match="no README.md"):
        push_run(tmp_path / "nocard", "org/run")


def fake_hub(folder: Path, repo_id: str, requests: list):
    """An httpx MockTransport answering huggingface_hub's download requests for ``repo_id`` from ``folder``."""
    import httpx2

    files = {k.replace(os.sep, "/"): v for k, v in tree(folder).items()}

    def oid(data: bytes) -> str:  # git's blob id, as the Hub reports it for non-LFS files
        return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()

    def handler(request):
        requests.append(f"{request.method} {request.url.path}")
        path, resolve = request.url.path, f"/{repo_id}/resolve/"
        if path.startswith(f"/api/models/{repo_id}/revision/"):
            return httpx2.Response(200, json={"id": repo_id, "sha": COMMIT, "siblings": [{"rfilename": f} for f in files]})
        if path.startswith(f"/api/models/{repo_id}/tree/"):
            return httpx2.Response(200, json=[{"type": "file", "oid": oid(b), "size": len(b), "path": f}
                                              for f, b in files.items()])
        if path.startswith(resolve):
            name = path[len(resolve):].partition("/")[2]
            if name not in files:
                return httpx2.Response(404, headers={"X-Error-Code": "EntryNotFound"})
            data = files[name]
            headers = {"X-Repo-Commit": COMMIT, "ETag": f'"{oid(data)}"', "Content-Length": str(len(data))}
            return httpx2.Response(200, headers=headers, content=b"" if request.method == "HEAD" else data)
        return httpx2.Response(404)

    return httpx2.MockTransport(handler)


def plan(pipe):
    from vega_hf.testing_utils import synthetic_rows

    row = synthetic_rows(1, seed=3)[0]
    out = pipe(images=list(row["history_images"]), instruction="Turn left at the intersection.",
               past_actions=[[1.0, 0.0, 0.0]] * 3, num_inference_steps=2, num_trajectories=2, generator=torch.Generator().manual_seed(0))
    return np.asarray(out.trajectories)


def publish_and_cache(uploads, tmp_path, monkeypatch):
    """Push the embedded pipeline (upload captured), then fill ``tmp/hub`` from the fake Hub with
    huggingface_hub's own ``snapshot_download``; returns (cache, snapshot folder, published folder)."""
    import httpx2
    from huggingface_hub import snapshot_download
    from huggingface_hub.utils import _http

    from vega_hf import VegaPipeline

    VegaPipeline.from_pretrained(str(ASSET)).push_to_hub(REPO)
    published = uploads[0]["folder"]
    cache, requests = tmp_path / "hub", []
    monkeypatch.setattr(_http, "_GLOBAL_CLIENT_FACTORY", _http._GLOBAL_CLIENT_FACTORY)  # restored afterwards
    monkeypatch.setattr(_http, "_GLOBAL_CLIENT", None)
    _http.set_client_factory(lambda: httpx2.Client(transport=fake_hub(published, REPO, requests),
                                                   follow_redirects=True))
    snapshot = Path(snapshot_download(REPO, cache_dir=cache))
    _http.close_session()
    assert snapshot == cache / "models--org--vega-sim" / "snapshots" / COMMIT
    assert (cache / "models--org--vega-sim" / "refs" / "main").read_text() == COMMIT
    assert any(r.startswith("GET /org/vega-sim/resolve/") for r in requests)
    assert tree(snapshot) == tree(published)
    return cache, snapshot, published


def test_published_folder_loads_by_repo_id_from_the_hub_cache_offline(uploads, tmp_path, monkeypatch):
    import diffusers.utils.constants as dconst
    import httpx2
    from huggingface_hub import constants
    from huggingface_hub.utils import _http

    from vega_hf import VegaPipeline

    cache, _, _ = publish_and_cache(uploads, tmp_path, monkeypatch)

    # Offline: the library's own request hook refuses every request (HF_HUB_OFFLINE), and a request that got
    # past it would fail the test; the repo id resolves from the cache alone. The constants are read at
    # import, so they are set as well as the environment.
    def refuse(request):
        raise AssertionError(f"network use while offline: {request.method} {request.url}")

    _http.set_client_factory(lambda: httpx2.Client(event_hooks={"request": [_http.hf_request_event_hook]},
                                                   transport=httpx2.MockTransport(refuse)))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(dconst, "HF_HUB_OFFLINE", True, raising=False)
    monkeypatch.setattr(dconst, "HF_HUB_CACHE", str(cache), raising=False)
    try:
        hub_pipe = VegaPipeline.from_pretrained(REPO)
        assert hub_pipe.name_or_path == REPO
        np.testing.assert_array_equal(plan(hub_pipe), plan(VegaPipeline.from_pretrained(str(ASSET))))
    finally:
        _http.close_session()


@pytest.mark.slow  # ~15 s more: a fresh interpreter imports torch and diffusers
def test_published_folder_loads_offline_in_a_fresh_process(uploads, tmp_path, monkeypatch):
    """The same with the environment alone (HF_HUB_OFFLINE=1, HF_HUB_CACHE), as a user would run it."""
    from vega_hf import VegaPipeline

    cache, _, _ = publish_and_cache(uploads, tmp_path, monkeypatch)
    script = ("import numpy as np, sys, torch; sys.path.insert(0, sys.argv[1]); torch.set_num_threads(1)\n"
              "from test_hub import plan\nfrom vega_hf import VegaPipeline\n"
              f"np.save(sys.argv[2], plan(VegaPipeline.from_pretrained({REPO!r})))\n")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HUB_CACHE": str(cache), "HF_HOME": str(tmp_path / "home")}
    subprocess.run([sys.executable, "-c", script, str(Path(__file__).parent), str(tmp_path / "plan.npy")],
                   env=env, check=True, capture_output=True, timeout=300)
    np.testing.assert_array_equal(np.load(tmp_path / "plan.npy"), plan(VegaPipeline.from_pretrained(str(ASSET))))


def test_lora_run_export_card_and_push(data_path, uploads, tmp_path):
    from vega_hf.testing_utils import tiny_overrides
    from vega_hf.training.config import load_train_config
    from vega_hf.training.export import push_run
    from vega_hf.training.loop import TrainingRun

    cfg = load_train_config(None, tiny_overrides(data_path, str(tmp_path / "run"), steps=1) + [
        "export.enabled=true", "lora.enabled=true", "lora.r=4", "lora.alpha=8", "lora.experts=[act]"])
    result = TrainingRun(cfg).run()
    folder = Path(result.export_dir)
    meta = check_card(folder / "README.md")
    assert "lora" in meta["tags"] and meta["license"] == "apache-2.0" and "base_model" not in meta
    card = (folder / "README.md").read_text()
    assert "- Fine-tuning: LoRA (peft), rank 4, alpha 8, dropout 0, on q_proj" in card and "of the act expert(s)" in card
    assert "1 process, no distributed backend, full precision (fp32)" in card
    push_run(folder, "org/lora-run")
    uploaded = tree(uploads[0]["folder"])
    assert "lora_adapter/adapter_config.json" in uploaded and uploaded == tree(folder)
