"""Route a Hugging Face Llama VLA: dense and routed control steps, side by side.

Builds a tiny random ``transformers`` ``LlamaModel`` (no download), wraps it as the backbone of
a VLA (``ac2vla_rl.models.hf_llama.llama_vla``: vision patches, instruction, proprio and readout
tokens, a DiT action head), and runs it through the same routed step as the shipped teacher:

1. forced-dense routing (every token, every layer) and the dense model: the same ``z`` and chunk;
2. routed steps that keep 40% of the vision tokens (hard compaction, RoPE positions kept) and
   skip one of the layers (not called), with the FLOPs share from the Llama cost model;
3. a repeated frame that reuses the cached cognition feature (no layer runs).

Run it (needs the ``[hf]`` extra: ``pip install -e ".[hf]"``)::

    python examples/route_hf_llama.py
    python examples/route_hf_llama.py --layers 4 --hidden 128
"""

from __future__ import annotations

import argparse

import torch
from transformers import LlamaConfig

from ac2vla_rl.models.cache import CacheState
from ac2vla_rl.models.hf_llama import llama_vla
from ac2vla_rl.models.routed import RoutedVLA
from ac2vla_rl.models.routing import RoutingConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layers", type=int, default=3, help="decoder layers (2-4)")
    parser.add_argument("--hidden", type=int, default=64, help="hidden size (64-128)")
    parser.add_argument("--envs", type=int, default=2, help="envs stepped as one batch")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if not 2 <= args.layers <= 8 or args.hidden % 16:
        parser.error("--layers must be in [2, 8] and --hidden a multiple of 16")
    torch.manual_seed(args.seed)
    cfg = LlamaConfig(
        hidden_size=args.hidden,
        intermediate_size=2 * args.hidden,
        num_hidden_layers=args.layers,
        num_attention_heads=4,
        num_key_value_heads=2,
        vocab_size=8,
    )
    vla = llama_vla(cfg, seed=args.seed).eval()
    b = args.envs
    pixels = torch.randint(0, 256, (b, 3, 84, 84), dtype=torch.uint8)
    proprio, task_id = torch.randn(b, 9), torch.arange(b)[:, None] % 4
    context = dict(
        prev_action=torch.zeros(b, 7), delta_norm=torch.zeros(b, 1), step_count=torch.zeros(b, 1)
    )

    def run(routing: RoutingConfig, cache: CacheState | None = None):
        routed = RoutedVLA(vla, routing=routing)
        gen = torch.Generator().manual_seed(args.seed)
        return routed.step(pixels, proprio, task_id, cache=cache, generator=gen, **context)

    with torch.inference_mode():
        z = vla.forward_z(pixels, proprio, task_id)
        chunk = vla.sample_actions(z, torch.Generator().manual_seed(args.seed))
        dense = run(RoutingConfig(mode="dense"))
        same = torch.equal(dense.z, z) and torch.equal(dense.chunk, chunk)
        print(f"Llama backbone: {args.layers} layers, hidden {args.hidden}, {b} envs")
        print(f"forced-dense routed == dense: {same} (z and action chunk, exactly)")
        routed = run(RoutingConfig(mode="tokens+layers", keep_ratio=0.4, num_layers_skipped=1))
        share = (routed.flops / dense.flops).squeeze(-1)
        print(
            f"routed (40% of vision tokens, 1 layer skipped): tokens kept "
            f"{routed.token_mask.sum(-1).tolist()} of {vla.config.n_vision}, layers run "
            f"{routed.layer_mask.sum(-1).tolist()} of {args.layers}, FLOPs share "
            f"{', '.join(f'{s:.1%}' for s in share.tolist())}"
        )
        cached = RoutingConfig(mode="cache", tau_cache=0.0)
        cache = CacheState.empty(b, slots=4, dim=vla.config.d_model)
        first = run(cached, cache)
        second = run(cached, first.cache)
        share = (second.flops / dense.flops).squeeze(-1)
        print(
            f"repeated frame: cache hit {second.hit.squeeze(-1).tolist()}, z reused exactly: "
            f"{torch.equal(second.z, first.z)}, FLOPs share "
            f"{', '.join(f'{s:.1%}' for s in share.tolist())}"
        )
    if not same:
        raise SystemExit("forced-dense routing differs from the dense model")


if __name__ == "__main__":
    main()
