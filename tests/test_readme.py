"""The README's set-up section and its config example stay true."""

from __future__ import annotations

from pathlib import Path

from dgfusion.config import load_config

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def _indented_block(starting_with: str) -> str:
    start = README.index(starting_with)
    return "\n".join(line[4:] for line in README[start:].split("\n\n")[0].splitlines())


def test_setup_has_exactly_the_two_commands():
    setup = README.split("## Set-up")[1].split("\n## ")[0]
    commands = [line.strip() for line in setup.splitlines() if line.startswith("    ")]
    assert commands == ["bash scripts/demo.sh", "bash scripts/test.sh"]
    assert (Path(__file__).resolve().parents[1] / ".ci" / "run").read_text().count("bash scripts/test.sh") == 1


def test_ablation_example_loads(tmp_path):
    path = tmp_path / "ablation.yaml"
    path.write_text(_indented_block("    base: dgfusion_paper"))
    cfg = load_config(path)
    dg = cfg.dgfusion
    assert cfg.name == "dgfusion_paper" and dg.use_instance_match and not dg.use_pgie and dg.use_igpe
    assert (dg.grouping, dg.key_samples, dg.gamma) == ("collision", "center", 0.5)
    assert dg.eta == load_config("dgfusion_paper").dgfusion.eta  # untouched keys keep the base's values
