"""Copy the main table of results/tables/table.md (and how it was made) into the README, between
its `<!-- tables:begin -->` and `<!-- tables:end -->` markers, so that the README's table is the
one `results.json` holds. Run from the repository root after a `--phases report` run."""

import json
import re
from pathlib import Path

out = Path("results/tables")
res = json.loads((out / "results.json").read_text())
table = (out / "table.md").read_text()
main = table.split("\n### ", 2)
section = main[0] if main[0].startswith("### Methods") else ""
m = res["machine"]
first, last = res["episodes"]["main"]
body = "\n".join(
    [
        f"Made by `{res['command']}` from the stored blocks (episodes {first}-{last} of every task"
        f" and method; `results/tables/results.json`, `results/tables/table.md`), on "
        f"{m.get('cpu', 'this machine')} with {m.get('cores')} cores, torch {m.get('torch')}.",
        "Not yet measured: " + ", ".join(res["missing"]) + "." if res["missing"] else "",
        "",
        section.replace("### Methods side by side", "#### Methods side by side").strip(),
    ]
)
both = table.split("\n### Both suites", 1)
if len(both) == 2:  # the standard and the perturbed suite side by side
    body += "\n\n#### Both suites" + both[1].split("\n### ", 1)[0].rstrip()
readme = Path("README.md")
text = readme.read_text()
new = re.sub(
    r"<!-- tables:begin -->.*<!-- tables:end -->",
    lambda _: f"<!-- tables:begin -->\n{body}\n<!-- tables:end -->",
    text,
    flags=re.S,
)
readme.write_text(new)
print(body)
