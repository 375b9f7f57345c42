"""The stage registry (vipra_jax/registry/stages.py) is the one stage list: the pipeline's chains, the store's
make targets, the stage-id tests, the Makefile and the table in docs/stages.md all follow it, and a toy stage
registered beside the real ones appears in each."""

import re
from pathlib import Path

import pytest
import toy_stages

from stages import pipeline
from stages.pipeline import build_chain, registered_stages
from vipra_jax import artifacts
from vipra_jax import config as C
from vipra_jax.artifacts import Store
from vipra_jax.config import ConfigError
from vipra_jax.registry import stages as S

ROOT = Path(__file__).resolve().parents[1]
TINY = C.preset("tiny")
TOY = (
    S.StageEntry("toy_videos", "toy_stages", "VIDEOS", "toy", ("pretrained",)),
    S.StageEntry("toy_stats", "toy_stages", "STATS", "toy ARGS='--stats'", ("pretrained",)),
)
# A row of docs/stages.md's table: | `name` | `module` | reads | inputs | schema | resumable | payload |
ROW = re.compile(r"^\| `(\w+)` \| `(\w+)` \|[^|]*\|[^|]*\| (\d+) \| *(yes)? *\|")


def table_problems(doc: str, entries) -> list[str]:
    """What the table of docs/stages.md, "The stages", gets wrong about the registered stages (one line each)."""
    table = doc.split("## The stages", 1)[1].split("\n## ", 1)[0]
    rows = {m[1]: m for m in map(ROW.match, table.splitlines()) if m}
    out = [f"{n}: in the table, not in the registry" for n in rows if n not in {e.name for e in entries}]
    if not out and list(rows) != [e.name for e in entries if e.name in rows]:
        out.append(f"rows in the order {list(rows)}, not the registry's")
    for e, stage in zip(entries, registered_stages(entries), strict=True):
        m = rows.get(e.name)
        if m is None:
            out.append(f"{e.name}: registered, not in the table")
            continue
        want = (e.module.removeprefix("stages."), str(stage.schema_version), "yes" if stage.resumable else None)
        if (m[2], m[3], m[4]) != want:
            out.append(f"{e.name}: the table says module/schema/resumable {(m[2], m[3], m[4])}, the stage {want}")
    return out


def make_targets(makefile: str) -> set[str]:
    """The Makefile's documented targets (`name: ... ## description`)."""
    return set(re.findall(r"^([a-z][a-z-]*):[^\n#]*## ", makefile, re.M))


def test_every_list_of_stages_is_the_registrys():
    stages = registered_stages()
    assert [s.name for s in stages] == [e.name for e in S.STAGES]
    assert len(stages) == 17 and stages[0].name == "videos" and stages[-1].name == "ablations"
    assert S.make_targets() == artifacts.MAKE_TARGET and artifacts.MAKE_TARGET["labels"] == "latent"
    assert artifacts.MAKE_TARGET["eval_visuomotor"] == "eval ARGS='--finetune.init visuomotor'"
    # every producer a stage names is registered before it
    seen: set[str] = set()
    for s in stages:
        assert set(s.inputs.values()) <= seen, s.name
        seen.add(s.name)


def test_the_makefile_has_every_registered_make_target():
    targets = make_targets((ROOT / "Makefile").read_text())
    assert {"data", "latent", "eval", "report"} <= targets
    assert {t.split()[0] for t in S.make_targets().values()} <= targets
    assert "toy" not in targets  # the check can fail: a toy make target is not in the Makefile


def test_the_docs_table_lists_every_registered_stage():
    doc = (ROOT / "docs" / "stages.md").read_text()
    assert table_problems(doc, S.STAGES) == []
    wrong = doc.replace("| `pretrain` | `pretrain` | data.horizon, pretrain |", "| `pretrain` | `latent` | x |")
    assert table_problems(wrong, S.STAGES) == [
        "pretrain: the table says module/schema/resumable ('latent', '1', 'yes'), the stage ('pretrain', '1', 'yes')"
    ]


def test_each_chain_builds_what_its_policy_reads_and_nothing_else():
    names = {init: [e.name for e in S.chain(init)] for init in S.CHAINS}
    trunk = ["videos", "demos", "latent", "labels", "tokenizer", "image_tokens", "demo_image_tokens"]
    assert names["pretrained"] == [*trunk, "pretrain", "finetune", "eval"]
    # Scratch reads no latent actions and no video tokens: its chain trains no LAM (on a shared store a Scratch worker
    # builds the tokenizer while a ViPRA worker trains the LAM)
    assert names["scratch"] == ["videos", "demos", "tokenizer", "demo_image_tokens", "finetune_scratch", "eval_scratch"]
    assert names["visuomotor"] == ["demos", "finetune_visuomotor", "eval_visuomotor"]
    with pytest.raises(ValueError, match="finetune.init: expected one of"):
        S.chain("teleop")
    with pytest.raises(ValueError, match=r"STAGES toy_videos.chains: \['teleop'\] are not chains"):
        S.check((S.StageEntry("toy_videos", "toy_stages", "VIDEOS", "toy", ("teleop",)),))


def test_a_registered_toy_stage_appears_in_the_pipeline_the_make_map_and_the_docs_check(tmp_path):
    entries = S.STAGES + TOY
    S.check(entries)
    assert [e.name for e in S.chain("pretrained", entries)][-2:] == ["toy_videos", "toy_stats"]
    assert S.make_targets(entries)["toy_stats"] == "toy ARGS='--stats'"
    doc = (ROOT / "docs" / "stages.md").read_text()
    assert table_problems(doc, entries) == [
        "toy_videos: registered, not in the table",
        "toy_stats: registered, not in the table",
    ]
    rows = (
        "| `toy_videos` | `toy_stages` | data, collect | — | 1 | | x |\n"
        "| `toy_stats` | `toy_stages` | data | videos ← toy_videos | 1 | | y |\n"
    )
    with_rows = doc.replace("\n\\* optional role.", "\n" + rows + "\n\\* optional role.", 1)
    assert table_problems(with_rows, entries) == []
    # the pipeline walks the toy chain: toy_stats gets the toy_videos artifact it names as its `videos` input
    toy_stages.CALLS.clear()
    out = build_chain(TINY, 0, Store(tmp_path), log=lambda s: None, entries=TOY)
    assert list(out) == ["toy_videos", "toy_stats"] and toy_stages.CALLS == ["toy_videos", "toy_stats"]
    assert out["toy_stats"].manifest["inputs"] == {"videos": out["toy_videos"].id}
    # a chain whose stage names a producer no earlier entry builds is refused naming it
    with pytest.raises(ConfigError, match=r"toy_stats needs \['videos <- toy_videos'\]"):
        build_chain(TINY, 0, Store(tmp_path), log=lambda s: None, entries=TOY[1:])
    assert pipeline.STAGE_REGISTRY is S.STAGES
