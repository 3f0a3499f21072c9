import re

from tests.conftest import ROOT


def test_readme_quick_start_matches_ci():
    ci = (ROOT / ".ci" / "run").read_text()
    cmd = re.search(r"^TEST_CMD='(.+)'$", ci, re.M).group(1)
    readme = (ROOT / "README.md").read_text()
    assert cmd in readme
    block = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    commands = [ln for ln in re.findall(r"```(?:bash|sh)?\n(.*?)```", block, re.S)[0].splitlines()
                if ln.strip() and not ln.startswith("#")]
    assert len(commands) == 2 and commands[1] == cmd
    assert "bench run configs/" in commands[0] or "bench compare" in commands[0]


def test_every_config_key_is_documented():
    from bench.config import (
        ConstraintsSection,
        ControllerSection,
        ExperimentSection,
        MetricsSection,
        ModelSection,
        PlantSection,
        QPSection,
        ReferenceSection,
    )
    from bench.controllers import CONTROLLERS
    from bench.plants import PLANTS

    readme = (ROOT / "README.md").read_text()
    sections = {"experiment": ExperimentSection, "plant": PlantSection, "model": ModelSection,
                "reference": ReferenceSection, "qp": QPSection, "controller": ControllerSection,
                "constraints": ConstraintsSection, "metrics": MetricsSection}
    for sec, model in sections.items():
        for key in model.model_fields:
            assert f"`{sec}.{key}`" in readme, f"{sec}.{key} is not in the README"
    from bench.sweep import SWEEP_KEYS

    for key in SWEEP_KEYS:
        assert f"`sweep.{key}`" in readme, f"sweep.{key} is not in the README"
    from bench.sampling import ROBUSTNESS_KEYS

    for key in ROBUSTNESS_KEYS:
        assert f"`robustness.{key}`" in readme, f"robustness.{key} is not in the README"
    from dataclasses import fields

    from bench import registry

    own = dict(PLANTS, maglev=registry.get("plant", "maglev"))  # bench's, by entry point
    for name, cls in own.items():
        for f in fields(cls.Params):
            assert f"`plant.params.{f.name}`" in readme
    for name, cls in CONTROLLERS.items():
        for f in fields(cls.Params):
            assert f"`controller.{f.name}`" in readme, f"{name}: {f.name}"


def _prose(text: str) -> str:
    """Return markdown without its fenced code blocks, HTML comments and inline code."""
    text = re.sub(r"^```.*?^```[^\n]*$", "", text, flags=re.S | re.M)
    text = re.sub(r"<!--.*?-->", "", text, flags=re.S)
    return re.sub(r"`[^`\n]*`", "code", text)


def _anchors(path) -> set[str]:
    """Return the anchors GitHub makes for a markdown file's headings (not those in code)."""
    seen: dict[str, int] = {}
    out, inside = set(), False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            inside = not inside
        m = None if inside else re.match(r"#{1,6} (.+)", line)
        if m:
            title = m.group(1).replace("`", "").strip().lower()
            slug = re.sub(r"[^\w\- ]", "", title).replace(" ", "-")
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def _doc_pages():
    return sorted((ROOT / "docs").glob("*.md"))


def _links(path):
    """Return the relative link targets of a markdown file (not those in code)."""
    targets = re.findall(r"\]\(([^)\s]+)\)", _prose(path.read_text()))
    return [t for t in targets if not re.match(r"[a-z]+:", t)]


def test_every_relative_link_resolves():
    files = [ROOT / "README.md", *_doc_pages()]
    checked = 0
    for src in files:
        for target in _links(src):
            where, _, anchor = target.partition("#")
            dest = (src.parent / where).resolve() if where else src
            assert dest.is_relative_to(ROOT), f"{src.name}: {target} leaves the repository"
            assert dest.exists(), f"{src.relative_to(ROOT)}: {target} does not exist"
            if anchor:
                assert dest.suffix == ".md", f"{src.name}: {target}: an anchor in a non-page"
                assert anchor in _anchors(dest), \
                    f"{src.relative_to(ROOT)}: {target}: no such heading in {dest.name}"
            checked += 1
    assert checked > 20  # the README and the pages do link to each other


def test_every_docs_page_is_linked_from_the_readme():
    pages = _doc_pages()
    assert pages, "docs/ has no pages"
    linked = {(ROOT / t.partition("#")[0]).resolve() for t in _links(ROOT / "README.md")}
    for page in pages:
        assert page.resolve() in linked, f"{page.name} is not linked from the README"
        assert any(t.partition("#")[0] == "../README.md" for t in _links(page)), \
            f"{page.name} does not link back to the README"


def test_the_readme_controller_example_is_the_tested_one():
    from tests.test_adding_a_controller import MODULE

    readme = (ROOT / "README.md").read_text()
    section = readme.split("### Add a controller", 1)[1].split("\n## ", 1)[0]
    block = section.split("```python\n", 1)[1].split("```", 1)[0]
    shown = block.split("\n", 1)[1]  # after the comment naming the file
    assert shown == MODULE  # the module the test writes into the user's package
    tomls = [t.split("```")[0] for t in section.split("```toml\n")[1:]]
    assert 'state_feedback = "mylab.state_feedback:StateFeedback"' in tomls[0]
    toml = tomls[1]
    test_file = (ROOT / "tests" / "test_adding_a_controller.py").read_text()
    assert 'name = "mylab.state_feedback:StateFeedback"' in toml and \
        'name = "mylab.state_feedback:StateFeedback"' in test_file
    gains = re.search(r"^K = (\[.*?\])", toml, re.M).group(1)
    assert f"K = {gains}" in test_file  # the gains the test runs


def test_the_readme_plant_example_is_the_tested_one():
    from tests.test_symbolic import SYMBOLIC_PENDULUM

    readme = (ROOT / "README.md").read_text()
    section = readme.split("### Add a plant", 1)[1].split("### Add a controller", 1)[0]
    block = section.split("```python\n", 1)[1].split("```", 1)[0]
    assert block.split("\n", 1)[1] == SYMBOLIC_PENDULUM  # after the comment naming the file
