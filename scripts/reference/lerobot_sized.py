"""LeRobot 0.4.4's PI05Pytorch at any size, and inputs in its argument layout.

LeRobot hard-codes π0.5's sizes: the Gemma variants (`get_gemma_config`), the SigLIP tower, the
2048-wide projector and the 257,152-token vocabulary. `resize(...)` patches `modeling_pi05` so that
`PI05Pytorch(PI05Config(...))` builds a model with the widths, depths and vocabulary given, which is
how the reference runs at π-Drive's `tiny` / `small` presets and at the parity fixture's size.
`restore()` undoes it. `random_inputs(...)` draws the arguments of `PI05Pytorch.forward` and
`sample_actions`.

Two facts the fixture depends on: LeRobot's training forward assumes 8 attention heads (use
`num_heads=8` in small configs), and at LeRobot's initialisation the adaRMS `dense` layers are zero,
so the expert ignores the prefix until every weight is randomised.
"""
import torch
import lerobot.policies.pi05.modeling_pi05 as modeling

_ORIGINAL = {
    "get_gemma_config": modeling.get_gemma_config,
    "PaliGemmaForConditionalGeneration": modeling.PaliGemmaForConditionalGeneration,
    "GemmaForCausalLM": modeling.GemmaForCausalLM,
}


def resize(backbone, expert, vision, vocab):
    """Patches `modeling_pi05` to build the given sizes.

    backbone, expert: dicts of GemmaConfig keys (width, depth, mlp_dim, num_heads, num_kv_heads,
    head_dim); vision: SigLIP config keys (hidden_size, intermediate_size, num_hidden_layers,
    num_attention_heads, patch_size, image_size); vocab: the vocabulary size of both text models.
    """

    def gemma_config(variant):
        return modeling.GemmaConfig(**(backbone if variant == "gemma_2b" else expert))

    def paligemma(config):
        vc = config.vision_config
        for key, value in vision.items():
            setattr(vc, key, value)
        width = config.text_config.hidden_size
        # PaliGemmaWithExpertModel fixes the projector at 2048; it must be the backbone's width.
        vc.projection_dim = width
        config.projection_dim = width
        config.hidden_size = width
        config.text_config.num_image_tokens = (vc.image_size // vc.patch_size) ** 2
        config.text_config.vocab_size = vocab
        config._vocab_size = vocab
        config.image_token_index = vocab
        return _ORIGINAL["PaliGemmaForConditionalGeneration"](config=config)

    def gemma_lm(config):
        config.vocab_size = vocab
        return _ORIGINAL["GemmaForCausalLM"](config=config)

    modeling.get_gemma_config = gemma_config
    modeling.PaliGemmaForConditionalGeneration = paligemma
    modeling.GemmaForCausalLM = gemma_lm


def restore():
    """Undoes `resize`."""
    for name, value in _ORIGINAL.items():
        setattr(modeling, name, value)


def random_inputs(cfg, batch, n_images, n_tokens, vocab, seed=0):
    """(images, image masks, tokens, token masks, actions, noise, time) for `PI05Pytorch`.

    Images in [-1, 1]; the last quarter of the tokens is padding, as a real prompt padded to its
    maximum length has; the flow time is 0.37 for every sample.
    """
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_resolution
    images = [torch.rand(batch, 3, h, w, generator=g) * 2 - 1 for _ in range(n_images)]
    image_masks = [torch.ones(batch, dtype=torch.bool) for _ in range(n_images)]
    tokens = torch.randint(0, vocab, (batch, n_tokens), generator=g)
    token_masks = torch.ones(batch, n_tokens, dtype=torch.bool)
    token_masks[:, n_tokens * 3 // 4 :] = False
    actions = torch.randn(batch, cfg.chunk_size, cfg.max_action_dim, generator=g)
    noise = torch.randn(batch, cfg.chunk_size, cfg.max_action_dim, generator=g)
    time = torch.full((batch,), 0.37)
    return images, image_masks, tokens, token_masks, actions, noise, time
