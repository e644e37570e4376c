"""The serving fast paths give the eager fp32 policy's outputs within a stated tolerance.

One fixed episode (12 Acts, fixed images and states):
- the ONNX Runtime encoder, on the shipped tiny checkpoint: features within 1e-4, actions within
  1e-4 of the eager encoder;
- its int8 version (onnx-int8), on the frozen MAE ViT of training/fruit-tiny-next: every token's
  cosine with the eager one >= 0.999, features within 0.05, actions within 0.01, mean within 1e-3;
- on the frozen-ViT 7-step model (training/fruit-tiny-next), int8 weights (weight-only) in the
  backbone and the DiT: actions within 0.05, mean within 0.01; fbgemm's dynamic int8: actions
  within 0.1, mean within 0.02. (The shipped keypoint-CNN model, v4, exceeds the max bounds: 0.26 /
  0.91 over 100 Acts, where one gripper value crosses over; its closed loop keeps Avg. Len., README
  "Serving precision and the encoder runtime".)
(Measured max differences are in the README, "Serving precision and the encoder runtime"; these
bounds leave a few times that.) No timing here: palm-bench measures speed.
"""

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from palm.artifact_cache import LOCK_FILE
from palm.checkpoint import default_checkpoint_dir
from palm.compiled_stages import DenoiseStep, _Stage, compiled_stage, encoder_stage_pays, stage_key
from palm.encoder_runtime import missing_onnx_packages
from palm.hardware import native_int8_dot
from palm.model.quant import Int8WeightOnlyLinear, quantize_model
from palm.policy import PALMPolicy

needs_onnx = pytest.mark.skipif(bool(missing_onnx_packages()), reason="palm-serving[onnx] is not installed")


@pytest.fixture(scope="module")
def shipped():
    torch.set_num_threads(1)
    return PALMPolicy.from_checkpoint(default_checkpoint_dir())


@pytest.fixture(scope="module")
def frozen_vit():
    """The frozen-ViT 7-step model carried in training/: the int8 budget below was set on it (the
    shipped keypoint-CNN default exceeds it, README "Serving precision")."""
    torch.set_num_threads(1)
    return PALMPolicy.from_checkpoint(Path(__file__).resolve().parents[2] / "training" / "fruit-tiny-next")


def episode(policy: PALMPolicy, acts: int = 12) -> np.ndarray:
    """The actions of one fixed episode: (acts, chunk, 7)."""
    rng = np.random.default_rng(7)
    ep = policy.new_episode("put the grape on the white bowl", seed=5)
    size = policy.spec.cameras[0][1]
    out = []
    for _ in range(acts):
        images = {name: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for name, _, _ in policy.spec.cameras}
        state = np.concatenate([rng.normal(0, 0.05, 6), [rng.integers(0, 2)]]).astype(np.float32)
        out.append(policy.step(ep, images, state).actions)
    return np.stack(out)


def camera_batch(policy: PALMPolicy) -> torch.Tensor:
    """Fixed random frames, uint8 (3, 2, H, W, 3): batch 3 x 2 cameras (the exported batch size is not fixed)."""
    size = policy.spec.cameras[0][1]
    return torch.from_numpy(np.random.default_rng(0).integers(0, 256, (3, 2, size, size, 3), dtype=np.uint8))


@needs_onnx
def test_onnx_encoder_matches_eager_features_and_actions(shipped, tmp_path):
    fast = PALMPolicy(shipped.model, shipped.text_encoder, encoder_runtime="onnx", encoder_cache=tmp_path)
    images = camera_batch(shipped)
    with torch.inference_mode():
        eager = shipped.vision_features(images)
    onnx = fast.vision_features(images)
    assert onnx.shape == eager.shape and onnx.dtype == torch.float32
    assert (onnx - eager).abs().max().item() < 1e-4
    np.testing.assert_allclose(episode(fast), episode(shipped), atol=1e-4, rtol=0)
    # exported once: a second policy re-uses the cached file
    files = list(tmp_path.glob("vit-*.onnx"))
    assert len(files) == 1
    again = PALMPolicy(shipped.model, shipped.text_encoder, encoder_runtime="onnx", encoder_cache=tmp_path)
    assert again.onnx_encoder.path == files[0]


@needs_onnx
def test_onnx_int8_encoder_stays_within_its_budget(frozen_vit, tmp_path):
    fast = PALMPolicy(frozen_vit.model, frozen_vit.text_encoder, encoder_runtime="onnx-int8", encoder_cache=tmp_path)
    images = camera_batch(frozen_vit)
    with torch.inference_mode():
        eager = frozen_vit.vision_features(images)
        int8 = fast.vision_features(images)
    assert int8.shape == eager.shape and int8.dtype == torch.float32
    assert torch.nn.functional.cosine_similarity(int8, eager, dim=-1).min().item() >= 0.999
    difference = (int8 - eager).abs().max().item()
    assert 0 < difference < 0.05  # quantized: different, but not by much
    actions = np.abs(episode(fast) - episode(frozen_vit))
    assert actions.max() < 0.01 and actions.mean() < 1e-3
    # the fp32 export and its int8 version (7-bit weights on a CPU without VNNI), each cached for the next policy
    int8_suffix = "-int8.onnx" if native_int8_dot() else "-int8r7.onnx"
    assert sorted(f.name.endswith(int8_suffix) for f in tmp_path.glob("vit-*.onnx")) == [False, True]
    assert fast.onnx_encoder.path.name.endswith(int8_suffix)
    # both cached files cut short (a disk that filled up, a copy that stopped): exported and quantized again
    for f in tmp_path.glob("vit-*.onnx"):
        f.write_bytes(f.read_bytes()[:1000])
    again = PALMPolicy(frozen_vit.model, frozen_vit.text_encoder, encoder_runtime="onnx-int8", encoder_cache=tmp_path)
    assert not again.onnx_encoder.from_cache
    with torch.inference_mode():
        assert torch.equal(again.vision_features(images), int8)


def test_onnx_encoder_refused_when_its_packages_are_missing(shipped, monkeypatch):
    import palm.encoder_runtime as runtime

    monkeypatch.setattr(runtime, "missing_onnx_packages", lambda: ["onnxruntime"])
    with pytest.raises(
        ValueError, match=r"^encoder_runtime: 'onnx' needs the packages onnxruntime.*palm-serving\[onnx\]"
    ):
        PALMPolicy(shipped.model, shipped.text_encoder, encoder_runtime="onnx")
    with pytest.raises(ValueError, match=r"^encoder_runtime: 'onnx-int8' needs the packages onnxruntime"):
        PALMPolicy(shipped.model, shipped.text_encoder, encoder_runtime="onnx-int8")
    with pytest.raises(ValueError, match=r"^encoder_runtime: expected one of \['torch', 'onnx', 'onnx-int8'\]"):
        PALMPolicy(shipped.model, shipped.text_encoder, encoder_runtime="tensorrt")


def test_onnx_encoder_refused_on_a_gpu_device():
    from palm.encoder_runtime import check_encoder_runtime

    with pytest.raises(ValueError, match="CPU only"):
        check_encoder_runtime("onnx", "cuda")


def test_int8_weight_only_linear_is_per_channel_and_close():
    torch.manual_seed(0)
    lin = torch.nn.Linear(64, 32)
    lin.weight.data[3] *= 100  # one loud channel must not cost the others their precision
    q = Int8WeightOnlyLinear(lin)
    assert q.qweight.dtype == torch.int8 and q.scale.shape == (32,)
    x = torch.randn(5, 64)
    with torch.no_grad():
        ref, out = lin(x), q(x)
    err = (out - ref).abs()
    quiet = [i for i in range(32) if i != 3]
    assert err[:, quiet].max() < 0.02 * ref[:, quiet].abs().max()
    assert err[:, 3].max() < 0.02 * ref[:, 3].abs().max()


@pytest.mark.parametrize("dtype, max_tol, mean_tol", [("int8", 0.05, 0.01), ("int8-dynamic", 0.1, 0.02)])
def test_int8_actions_stay_within_the_budget(frozen_vit, dtype, max_tol, mean_tol):
    shipped = frozen_vit
    fast = PALMPolicy(shipped.model, shipped.text_encoder, dtype=dtype)
    # only the backbone's and the DiT's Linears changed; the shared fp32 model is untouched
    assert not any(isinstance(m, torch.nn.Linear) and type(m) is torch.nn.Linear for m in fast.model.dit.modules())
    assert any(type(m) is torch.nn.Linear for m in fast.model.resampler.modules())
    assert all(type(m) is torch.nn.Linear for m in shipped.model.dit.modules() if "Linear" in type(m).__name__)
    diff = np.abs(episode(fast) - episode(shipped))
    assert diff.max() < max_tol and diff.mean() < mean_tol, (diff.max(), diff.mean())
    assert diff.max() > 0  # it is a different computation (the test could fail)


@pytest.fixture(scope="module")
def compile_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("compile-cache")


def test_compiled_stages_match_eager_at_batch_1_and_above_and_load_from_their_cache(shipped, compile_cache):
    """palm-serve --compile: the DiT's denoising step and the frame encoder compiled ahead of time (one
    graph each, the batch dynamic) are within 1e-4 of eager on one fixed episode and on a batch of
    three; the packages written to the cache folder are what a second policy loads, with the same outputs."""
    fast = PALMPolicy(shipped.model, shipped.text_encoder)
    fast.compile_stages(compile_cache)
    assert shipped.model.sampling_dit is None  # the shared model's own sampling stays eager
    stages = [fast.model.sampling_dit, fast.compiled_encode]
    assert [s.from_cache for s in stages] == [False, False]
    names = sorted(p.name for p in compile_cache.iterdir())
    assert names == sorted([LOCK_FILE] + [s.path.name for s in stages])  # no temp file
    diff = np.abs(episode(fast) - episode(shipped))
    assert 0 < diff.max() < 1e-4, diff.max()  # above 0: the compiled kernels ran (fused ops round differently)
    rng = np.random.default_rng(3)
    size = shipped.spec.cameras[0][1]
    cams = shipped.spec.cameras
    images = [{name: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for name, _, _ in cams} for _ in range(3)]
    states = [rng.normal(0, 0.05, 7).astype(np.float32) for _ in range(3)]

    def batch_actions(policy: PALMPolicy) -> np.ndarray:
        eps = [policy.new_episode("pick up the apple", seed) for seed in range(3)]
        return np.stack([r.actions for r in policy.step_batch(eps, images, states)])

    eager, compiled = batch_actions(shipped), batch_actions(fast)
    # the frame encoder gets the newest step's condition as a strided view: read at the example's strides
    # (no check in the package), rows 1 and 2 were other rows (1.8e-3 off here)
    np.testing.assert_allclose(compiled, eager, atol=1e-4)
    again = PALMPolicy(shipped.model, shipped.text_encoder)
    again.compile_stages(compile_cache)
    assert [again.model.sampling_dit.from_cache, again.compiled_encode.from_cache] == [True, True]
    np.testing.assert_array_equal(batch_actions(again), compiled)
    for dtype in ("fp32", "bf16"):  # a policy built on a compiled policy's model starts eager (bf16 copies the model)
        assert PALMPolicy(fast.model, shipped.text_encoder, dtype=dtype).model.sampling_dit is None
    with pytest.raises(ValueError, match="compile: runs with dtype fp32 or bf16"):
        PALMPolicy(shipped.model, shipped.text_encoder, dtype="int8").compile_stages(compile_cache)


@needs_onnx
def test_compile_with_the_onnx_encoder_compiles_the_sampling_step_only(shipped, compile_cache, tmp_path):
    onnx = PALMPolicy(shipped.model, shipped.text_encoder, encoder_runtime="onnx", encoder_cache=tmp_path)
    before = {p.name for p in compile_cache.iterdir()}  # run after the test above: its step's package
    onnx.compile_stages(compile_cache)
    assert onnx.compiled_encode is None
    step = onnx.model.sampling_dit.path.name
    assert onnx.model.sampling_dit.from_cache == (step in before)
    assert {p.name for p in compile_cache.iterdir()} - before <= {step}  # no encoder package
    diff = np.abs(episode(onnx) - episode(shipped))
    assert diff.max() < 1e-4, diff.max()


def test_the_frame_encoder_is_compiled_for_the_keypoint_cnn_run_by_torch_only():
    """Where compiling it was measured to pay (README "Compiled stages"): not a ViT, not an ONNX runtime."""
    assert encoder_stage_pays("cnn_keypoints", "torch")
    assert not encoder_stage_pays("cnn_keypoints", "onnx")
    assert not any(encoder_stage_pays(kind, "torch") for kind in ("mae_vit", "tiny_vit"))


def test_compiled_stage_key_follows_the_weights_and_the_precision(shipped):
    """A cached package's name changes with what its code depends on, so a stale one is never loaded."""
    step_args, _ = shipped._stage_arguments()
    cpu = torch.device("cpu")

    def key(dit, dtype="fp32"):
        return stage_key("sampling", DenoiseStep(dit, dtype, cpu), step_args, dtype, cpu)

    dit = shipped.model.dit
    assert key(dit) == key(dit)
    assert key(dit) != key(dit, "bf16")
    changed = copy.deepcopy(dit)
    with torch.no_grad():
        changed.final.linear.bias[0] += 1e-3
    assert key(dit) != key(changed)
    threads = torch.get_num_threads()
    before = key(dit)
    torch.set_num_threads(threads + 1)
    try:
        assert key(dit) != before  # the kernels' thread count is compiled in
    finally:
        torch.set_num_threads(threads)


def test_compile_cache_refuses_a_folder_others_can_write(shipped, tmp_path):
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    with pytest.raises(ValueError, match=r"^compile_cache: .*shared must be owned by this user and writable by nobody"):
        PALMPolicy(shipped.model, shipped.text_encoder).compile_stages(shared)


def test_quantize_model_names_the_field_on_a_bad_dtype(shipped):
    with pytest.raises(ValueError, match="^dtype: expected one of"):
        quantize_model(shipped.model, "int4")
    with pytest.raises(ValueError, match="^dtype: expected one of"):
        PALMPolicy(shipped.model, shipped.text_encoder, dtype="fp8")


def test_weight_bytes_per_step_fall_by_about_four_in_the_int8_parts(shipped):
    from palm.model.quant import weight_bytes_per_act
    from palm.policy_bench import one_step

    fast = PALMPolicy(shipped.model, shipped.text_encoder, dtype="int8")
    fp32 = weight_bytes_per_act(one_step(shipped), shipped.model)
    int8 = weight_bytes_per_act(one_step(fast), fast.model)
    for part in ("backbone", "dit"):
        assert 3.5 < fp32[part] / int8[part] < 4.0, part
    assert fp32["vision"] == int8["vision"]
    # the DiT's block weights are read once per sampling step: more bytes than the DiT holds
    held = sum(p.numel() * 4 for p in shipped.model.dit.parameters())
    assert fp32["dit"] > 5 * held


def test_palm_serve_refuses_the_onnx_encoder_in_one_line_when_missing(monkeypatch, capsys):
    import palm.encoder_runtime as runtime
    from palm_server.cli import main

    monkeypatch.setattr(runtime, "missing_onnx_packages", lambda: ["onnxruntime", "onnx"])
    rc = main(["--preset", "tiny", "--random-init", "--encoder-runtime", "onnx", "--grpc-port", "0", "--zmq-port", "0"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith("palm-serve: --encoder-runtime: 'onnx' needs the packages onnxruntime, onnx"), err
    assert len(err.splitlines()) == 1


def test_palm_bench_variants_are_checked_before_any_work(capsys):
    from palm_client.bench.cli import main
    from palm_client.bench.runs import parse_variant

    assert parse_variant("int8-dynamic-uncached-onnx") == ("int8-dynamic", False, "onnx", False)
    assert parse_variant("fp32") == ("fp32", True, "torch", False)
    assert parse_variant("int8-dynamic-onnx-int8") == ("int8-dynamic", True, "onnx-int8", False)
    assert parse_variant("fp32-uncached-onnx") == ("fp32", False, "onnx", False)
    assert parse_variant("bf16-uncached-compiled-onnx") == ("bf16", False, "onnx", True)
    with pytest.raises(SystemExit) as stop:  # argparse's one-line usage error
        main(["--modes", "inproc", "--inproc-variants", "fp32,int4-onnx"])
    assert stop.value.code == 2
    assert "DTYPE[-uncached][-compiled][-onnx|-onnx-int8]" in capsys.readouterr().err


class _TinyStage(_Stage):
    """A stage small enough to compile in seconds, for the cache's behaviour."""

    def __init__(self):
        super().__init__("fp32", torch.device("cpu"))
        self.fc = torch.nn.Linear(8, 8)

    def forward(self, images: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.fc(cond).relu() + images.float().mean()


def test_a_compiled_package_that_cannot_be_loaded_is_compiled_again(tmp_path):
    torch.manual_seed(0)
    stage, cpu = _TinyStage(), torch.device("cpu")
    example = (torch.zeros(2, 3, dtype=torch.uint8), torch.randn(2, 8))
    with torch.no_grad():
        first = compiled_stage("encode", stage, example, "fp32", cpu, tmp_path)
        first.path.write_bytes(first.path.read_bytes()[:2000])  # cut short
        again = compiled_stage("encode", stage, example, "fp32", cpu, tmp_path)
        assert again.path == first.path and not again.from_cache
        images, cond = torch.full((3, 3), 6, dtype=torch.uint8), torch.randn(3, 8)
        assert torch.allclose(again(images, cond), stage(images, cond), atol=1e-6)
        assert compiled_stage("encode", stage, example, "fp32", cpu, tmp_path).from_cache
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([LOCK_FILE, first.path.name])  # no temp file


def test_compile_without_a_cpp_compiler_is_refused_naming_the_option(tmp_path, monkeypatch):
    from torch._inductor.cpp_builder import cpp_compiler_search

    monkeypatch.setenv("PATH", str(tmp_path))  # no g++ there
    monkeypatch.delenv("TORCH_INDUCTOR_INSTALL_GXX", raising=False)
    cpp_compiler_search.cache_clear()
    try:
        example = (torch.zeros(2, 3, dtype=torch.uint8), torch.randn(2, 8))
        with pytest.raises(ValueError, match=r"^compile: needs a C\+\+ compiler .* or serve without --compile$"):
            compiled_stage("encode", _TinyStage(), example, "fp32", torch.device("cpu"), tmp_path / "cache")
    finally:
        cpp_compiler_search.cache_clear()  # the next compile searches the real PATH again
    assert not any(p.suffix == ".pt2" for p in (tmp_path / "cache").iterdir())
