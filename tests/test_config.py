"""The config has one source of defaults (the dataclasses), every option documented."""
from __future__ import annotations

from dataclasses import fields

import yaml

from profusion_live.config import SECTIONS, Config, default_yaml, field_docs, load_config, validate


def test_every_option_is_documented():
    for sec, cls in SECTIONS.items():
        docs = field_docs(cls)
        missing = [f.name for f in fields(cls) if len(docs.get(f.name, "").strip()) < 10]
        assert not missing, f"{sec}: options without a docstring: {missing}"
    assert set(SECTIONS) == {f.name for f in fields(Config)}


def test_defaults_come_from_the_dataclasses(tmp_path):
    assert load_config(None) == validate(Config())
    text = default_yaml()  # generated: written nowhere twice, so nothing can disagree
    p = tmp_path / "defaults.yaml"
    p.write_text(text)
    assert load_config(p) == Config()
    d = yaml.safe_load(text)
    assert {sec: list(v) for sec, v in d.items()} == {sec: [f.name for f in fields(c)] for sec, c in SECTIONS.items()}
    assert "# Voxel edge in metres" in text and "# RO iterations per frame." in text


def test_a_user_file_overrides_some_options_only(tmp_path):
    p = tmp_path / "u.yaml"
    p.write_text("tracking:\n  iterations: 7\n  start: zero\nvolume:\n")
    c = load_config(p)
    assert c.tracking.iterations == 7 and c.tracking.start == "zero"
    assert c.tracking.s0 == Config().tracking.s0 and c.volume == Config().volume and c.data == Config().data
