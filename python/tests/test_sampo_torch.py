"""Unit tests of sampo_torch that need no checkpoint: the operators against hand-computed
values and torch's own `F.interpolate`, the sampler's frequencies, and the paths the demo
checkpoints do not exercise (the motion-prompt slot, the reward head), on small random models,
as model/src/rollout.rs's tests check them. The equivalence with the Rust implementation on
real checkpoints is tests/python/check_sampo_torch.py's.

    python python/tests/test_sampo_torch.py      # or: pytest python/tests
"""
import math
import struct
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

# Tiny models: one thread is fastest, and on a loaded 2-core machine torch's spinning second
# thread makes a 16 px forward a hundred times slower.
torch.set_num_threads(1)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sampo_torch  # noqa: E402
from sampo_torch import ops  # noqa: E402
from sampo_torch.transformer import sequence_chunks  # noqa: E402


def models(motion_prompt=False, sharpen=True, seed=1):
    """model/src/rollout.rs's test models: a 16 px tokenizer and a 2-block transformer with
    the reward head, weights drawn from a seeded stream; `sharpen` draws the transformer's
    large (Linear weights at 3/√fan_in, embeddings at 1, biases zero): a freshly initialised
    head is nearly flat, and its greedy picks would all be one code."""
    tok_cfg = sampo_torch.TokenizerConfig(image_size=16, channels=[8, 8], norm_groups=8, embed_dim=4, codebook_size=11,
                                          context_scales=[1, 2, 4, 8], future_scales=[1, 2, 3], cross_attn_heads=2)
    cfg = sampo_torch.TransformerConfig(depth=2, width=32, heads=2, dropout=0.0, action_dim=3, reward_head=True,
                                        motion_prompt=motion_prompt)
    torch.manual_seed(seed)
    tok, model = sampo_torch.AsymmetricTokenizer(tok_cfg).eval(), sampo_torch.SampoTransformer(cfg, tok_cfg).eval()
    with torch.no_grad():
        for p in tok.parameters():
            p.add_(torch.randn_like(p) * 0.1)
        for name, p in model.named_parameters():
            if name.endswith("bias"):
                p.zero_()
            elif p.dim() == 2 and "level" not in name and "pos" not in name and p.shape[0] > 1:
                p.normal_(0.0, (3.0 if sharpen else 0.1) / p.shape[1] ** 0.5)  # Linear [out, in]
            elif "ln" not in name and "norm" not in name:
                p.normal_(0.0, 1.0 if sharpen else 0.02)
    return tok, model


def uniform(*shape, seed):
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def test_greedy_rollout_with_cache_equals_recomputation():
    tok, model = models()
    context, actions = uniform(2, 2, 3, 16, 16, seed=3), uniform(2, 3, 3, seed=4)
    cached = sampo_torch.rollout(tok, model, context, actions)
    recomputed = sampo_torch.rollout(tok, model, context, actions, attention="recompute")
    assert cached.codes.shape == (2, 3, 1 + 4 + 9)
    assert torch.equal(cached.codes, recomputed.codes)
    assert cached.frames.shape == (2, 3, 3, 16, 16)
    assert len(cached.codes.unique()) >= 2, "the greedy codes are not all one value (the test would be vacuous)"
    assert (cached.rewards - recomputed.rewards).abs().max() < 1e-4 * cached.rewards.abs().max()


def test_greedy_rollout_with_a_prompt_matches_too():
    tok, model = models(motion_prompt=True)
    context, actions, prompt = uniform(1, 2, 3, 16, 16, seed=3), uniform(1, 2, 3, seed=4), uniform(1, 3, 16, 16, seed=5)
    codes = []
    for p in (prompt, None):
        cached = sampo_torch.rollout(tok, model, context, actions, prompt=p)
        recomputed = sampo_torch.rollout(tok, model, context, actions, prompt=p, attention="recompute")
        assert torch.equal(cached.codes, recomputed.codes), f"prompt {'given' if p is not None else 'withheld'}"
        codes.append(cached.codes)
    assert not torch.equal(*codes), "the prompt changes the codes"


def test_a_withheld_prompt_is_masked_out_of_its_sample_only():
    tok, model = models(motion_prompt=True)
    frames, actions = uniform(2, 4, 3, 16, 16, seed=3), uniform(2, 2, 3, seed=4)
    with torch.no_grad():
        clip = tok.encode_clip(frames, 2)
        prompt = tok.context_f_hat(frames[:, 3:4]).reshape(2, 64, 4)
        args = (clip.context_f_hat, clip.teacher_forcing, actions)
        mixed = model(*args, prompt_f_hat=prompt, prompt_keep=[True, False])[0]
        kept, withheld = model(*args, prompt_f_hat=prompt)[0], model(*args)[0]
    assert (mixed[0] - kept[0]).abs().max() < 1e-4 * kept.abs().max()
    assert (mixed[1] - withheld[1]).abs().max() < 1e-4 * withheld.abs().max()
    assert (kept[1] - withheld[1]).abs().max() > 1e-3, "the prompt matters when kept"


def test_rollout_rewards_equal_the_teacher_forced_reward_head():
    tok, model = models()
    context, actions = uniform(2, 2, 3, 16, 16, seed=3), uniform(2, 3, 3, seed=4)
    r = sampo_torch.rollout(tok, model, context, actions, temperature=1.0, top_k=100, generator=torch.Generator().manual_seed(0))
    quant, offsets = tok.future.quantize, [0, 1, 5, 14]
    with torch.no_grad():
        frames = []
        for k in range(3):
            codes = [r.codes[:, k, offsets[s]:offsets[s + 1]] for s in range(3)]
            frames.append(torch.cat(quant.teacher_forcing_inputs(codes, tok.latent), 1))
        teacher_forcing = torch.stack(frames, 1)  # [b, 3, N − 1, e]
        _, hidden = model(tok.encode_context(context)[0], teacher_forcing, actions)
        forced = model.frame_rewards(hidden.reshape(2, 3, 14, -1)[:, :, -1].reshape(6, -1)).reshape(2, 3)
    assert (r.rewards - forced).abs().max() < 1e-4 * forced.abs().max(), (r.rewards, forced)
    assert (r.rewards - r.rewards[0, 0]).abs().max() > 1e-6, "rewards differ between frames"


def test_replaced_codes_are_what_the_future_decoder_decodes():
    tok, _ = models()
    frames = uniform(1, 3, 3, 16, 16, seed=3)
    with torch.no_grad():
        plain = tok(frames, 2)
        keep = [torch.full_like(i, -1) for i in plain.future_indices]
        assert torch.equal(tok(frames, 2, replace=keep).recon_future, plain.recon_future)
        other = [(i + 1) % tok.future.quantize.codebook_size for i in plain.future_indices]
        replaced = tok(frames, 2, replace=other)
        _, memory = tok.encode_context(frames[:, :2])
        assert (replaced.recon_future - tok.decode_future(other, memory)).abs().max() < 1e-4
        assert all(torch.equal(a, b) for a, b in zip(replaced.future_indices, plain.future_indices))


def test_gradients_reach_both_encoders():
    tok, model = models()
    tok.train()
    out = tok(uniform(1, 3, 3, 16, 16, seed=3), 2)
    (out.l1 + out.vq_context.sum() + out.vq_future.sum()).backward()
    for name in ("context.encoder.conv_in.weight", "future.encoder.conv_in.weight", "future.quantize.embedding.weight"):
        g = dict(tok.named_parameters())[name].grad
        assert g is not None and g.abs().sum() > 0, name


def frequencies(logits, draws=40_000, **sampling):
    rows = torch.tensor(logits).expand(draws, len(logits))
    picks = sampo_torch.sample_codes(rows, generator=torch.Generator().manual_seed(7), **sampling)
    return torch.bincount(picks, minlength=len(logits)).double() / draws


def assert_freq(got, want, draws=40_000):
    for g, w in zip(got.tolist(), want):
        sd = max(math.sqrt(w * (1 - w) / draws), 1e-9)
        assert abs(g - w) <= 5 * sd, (got, want)


def test_sampling_follows_top_k_top_p_and_temperature():
    logits = [math.log(p) for p in (0.5, 0.3, 0.15, 0.05)]
    assert_freq(frequencies(logits, top_k=2, top_p=1.0, temperature=1.0), [0.625, 0.375, 0, 0])
    assert_freq(frequencies(logits, top_k=0, top_p=0.7, temperature=1.0), [0.625, 0.375, 0, 0])
    assert_freq(frequencies(logits, top_k=0, top_p=0.9, temperature=1.0), [0.5 / 0.95, 0.3 / 0.95, 0.15 / 0.95, 0])
    assert_freq(frequencies(logits, top_k=0, top_p=1.0, temperature=1.0), [0.5, 0.3, 0.15, 0.05])
    z = 0.25 + 0.09 + 0.0225 + 0.0025
    assert_freq(frequencies(logits, top_k=0, top_p=1.0, temperature=0.5), [0.25 / z, 0.09 / z, 0.0225 / z, 0.0025 / z])


def test_greedy_is_argmax_ties_to_the_lowest_index():
    rows = torch.tensor([[0.1, 2.0, -1.0], [2.0, 0.0, 2.0]])
    assert sampo_torch.sample_codes(rows, temperature=0.0).tolist() == [1, 0]
    assert sampo_torch.sample_codes(rows, temperature=1.0, top_k=1).tolist() == [1, 0]


def test_phi_ties_at_ten_scales_break_as_numpy_does():
    assert [ops.phi_index(si, 10, 4) for si in range(10)] == [0, 0, 1, 1, 1, 2, 2, 3, 3, 3]
    assert [ops.phi_index(si, 5, 4) for si in range(5)] == [0, 1, 2, 2, 3]
    t = ops.linspace(1 / 12, 11 / 12, 4)
    assert t[3] == 11 / 12 and struct.pack(">d", t[1]).hex() == "3fd71c71c71c71c6"


def test_resizes_match_torch_interpolate():
    x = uniform(2, 3, 16, 16, seed=9)
    for pn in (1, 2, 3, 5, 8, 13):
        assert (ops.area_resize(x, pn) - F.interpolate(x, size=(pn, pn), mode="area")).abs().max() < 1e-6, pn
        small = uniform(2, 3, pn, pn, seed=pn)
        want = F.interpolate(small, size=(16, 16), mode="bicubic", align_corners=False)
        assert (ops.bicubic_resize(small, 16) - want).abs().max() < 1e-5, pn
    assert ops.area_weights(3, 2).tolist() == [[0.5, 0.5, 0.0], [0.0, 0.5, 0.5]]


def test_sincos_2d_encodes_row_then_column():
    cell = ops.sincos_2d(2, 3, 8)[5].tolist()  # cell (1, 2)
    want = [math.sin(1), math.sin(0.01), math.cos(1), math.cos(0.01), math.sin(2), math.sin(0.02), math.cos(2), math.cos(0.02)]
    assert max(abs(a - b) for a, b in zip(cell, want)) < 1e-6
    assert ops.sincos_2d(2, 2, 10)[:, 8:].abs().max() == 0, "channels past a multiple of 4 stay zero"


def test_block_causal_mask_is_the_printed_example():
    levels = ops.token_levels(1, [1, 2], 1)
    assert levels == [-1, 0, 1, 1, 1, 1]
    x, o = True, False
    assert ops.block_causal_blocked(levels).tolist() == [[o, x, x, x, x, x], [o, o, x, x, x, x]] + [[o] * 6] * 4


def test_hidden_keys_mask_the_chunks_that_see_them():
    chunks = sequence_chunks(ops.token_levels(3, [1, 2], 1), [3], hidden=range(1, 2), keep=[True, False])
    assert chunks[0].blocked.shape == (2, 3, 3)
    want = [[[s == 1 and j == 1 for j in range(3)] for _ in range(3)] for s in range(2)]
    assert chunks[0].blocked.tolist() == want


def test_configs_derive_what_model_rs_derives():
    cfg = sampo_torch.TransformerConfig.from_json('{"depth": 3, "mlp_ratio": 2.5}')
    assert (cfg.resolved_width, cfg.resolved_heads, cfg.mlp_width) == (192, 3, 480)
    assert abs(cfg.resolved_dropout - 0.0125) < 1e-15
    assert sampo_torch.TransformerConfig(depth=1, width=3, mlp_ratio=0.5).mlp_width == 2, "halves round away from zero"
    try:
        sampo_torch.TransformerConfig.from_json('{"depth": 2, "dropuot": 0.1}')
        raise AssertionError("an unknown key is refused")
    except sampo_torch.ConfigError as e:
        assert "dropuot" in str(e)


def test_weights_load_in_another_dtype():
    tok, model = models()
    for dtype in (torch.bfloat16, torch.float64):
        t, m = tok.to(dtype), model.to(dtype)
        r = sampo_torch.rollout(t, m, uniform(1, 2, 3, 16, 16, seed=3).to(dtype), uniform(1, 2, 3, seed=4).to(dtype))
        assert r.frames.dtype == torch.float32 and torch.isfinite(r.frames).all(), dtype


def test_a_damaged_checkpoint_is_skipped_for_the_next_newest():
    import hashlib, json, tempfile, warnings
    from safetensors.torch import save_file
    run = Path(tempfile.mkdtemp()) / "run"
    for step in (1, 2):
        folder = run / "checkpoints" / f"step_{step:08}"
        folder.mkdir(parents=True)
        save_file({"w": torch.full([4], float(step))}, str(folder / "model.safetensors"))
        data = (folder / "model.safetensors").read_bytes()
        entry = {"file": "model.safetensors", "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        (folder / "manifest.json").write_text(json.dumps({"step": step, "files": [entry]}))
    assert sampo_torch.resolve(run) == run / "checkpoints/step_00000002/model.safetensors"
    newest = run / "checkpoints/step_00000002/model.safetensors"
    damaged = bytearray(newest.read_bytes())
    damaged[-1] ^= 1
    newest.write_bytes(bytes(damaged))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert sampo_torch.resolve(run) == run / "checkpoints/step_00000001/model.safetensors"
    assert "sha256 differs" in str(caught[0].message)
    try:
        sampo_torch.resolve(newest.parent)
        raise AssertionError("a damaged checkpoint folder named outright loads")
    except sampo_torch.SampoCheckpointError as e:
        assert "sha256 differs" in str(e)


if __name__ == "__main__":
    tests = [(name, f) for name, f in sorted(globals().items()) if name.startswith("test_") and callable(f)]
    failed = 0
    for name, f in tests:
        try:
            f()
            print(f"ok    {name}")
        except Exception as e:  # report every test, then fail
            failed += 1
            print(f"FAIL  {name}: {type(e).__name__}: {e}")
    print(f"{len(tests) - failed} passed, {failed} failed")
    sys.exit(1 if failed else 0)
