# ruff: noqa
"""Open-loop check: relative squared error of z under uniformly random keep masks (cells on),
each teacher against its own dense z, on 256 demo frames. Output in zerr_random_masks.txt."""

import torch, ac2vla_rl
from ac2vla_rl.demos import load_demos
from ac2vla_rl.bc import BCDataset
from ac2vla_rl.policy import DenseVLAPolicy
from ac2vla_rl.models.vla import random_token_mask

torch.set_num_threads(2)
rb = load_demos("/work/data/demos")
ds = BCDataset.from_source(rb, chunk_len=16)
g = torch.Generator().manual_seed(0)
idx = torch.randint(0, len(ds), (256,), generator=g)
b = ds.get(idx)
for name, path in [("orig", ac2vla_rl.DEFAULT_TEACHER), ("td", "/work/data/td/teacher_td.pt")]:
    vla = DenseVLAPolicy.from_checkpoint(path).vla.eval()
    with torch.no_grad():
        V = vla.encode_vision(b["pixels"])
        E, m = vla.embed_text(b["task_id"])
        zd = vla.backbone_forward(V, E, m, b["proprio"])
        for keep in (0.4, 0.6):
            mask = random_token_mask(256, V.shape[1], keep, torch.Generator().manual_seed(1))
            z, _ = vla.compacted_z(V, E, m, b["proprio"], mask, cells=True)
            err = (z - zd).pow(2).sum(-1) / zd.pow(2).sum(-1)
            print(
                name,
                keep,
                "rel sq err mean %.4f p90 %.4f" % (err.mean(), err.quantile(0.9)),
                "|z| %.2f" % zd.norm(dim=-1).mean(),
            )
