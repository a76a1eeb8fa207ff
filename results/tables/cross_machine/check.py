"""Rerun stored episodes of the main table on this machine and compare them episode by episode.

The episodes are dense and ac2 on Lift and Stack, seeds 10000-10004, stored by an AMD EPYC. The
check compares success, lengths and per-episode FLOPs. Its output from an Intel Xeon is in
``output.txt``. Run it from the repository root:

    python results/tables/cross_machine/check.py
"""

import json

import ac2vla_rl
from ac2vla_rl.eval.suite import Setting, run_settings

if __name__ == "__main__":
    settings = [Setting("dense", dense=True), Setting("ac2", router="default")]
    here = run_settings(
        settings,
        ["Lift", "Stack"],
        5,
        10000,
        teacher=str(ac2vla_rl.DEFAULT_TEACHER),
        out="/tmp/cross_machine_check",
        block=5,
        workers=2,
    )
    for name in ("dense", "ac2"):
        for task in ("Lift", "Stack"):
            path = f"results/tables/main/episodes/{name}/{task}_10000_10.json"
            old = json.load(open(path))
            new = here[name][task]
            flops = [round(x["flops_per_step"]) for x in new["stats"]]
            old_flops = [round(x["flops_per_step"]) for x in old["stats"][:5]]
            print(
                name,
                task,
                "success",
                new["success"] == old["success"][:5],
                "lengths",
                new["lengths"],
                old["lengths"][:5],
                "flops",
                flops == old_flops,
            )
