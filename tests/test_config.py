"""Config: TOML onto frozen dataclasses, overrides, and errors that say what is allowed."""

from pathlib import Path

import pytest

from nerfvol import config as C

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_configs_load():
    names = sorted(p.name for p in (ROOT / "configs").glob("*.toml"))
    assert "default.toml" in names and "quick.toml" in names
    for p in (ROOT / "configs").glob("*.toml"):
        cfg = C.load(p)
        assert isinstance(cfg, C.Config)


def test_overrides_parse_types():
    cfg = C.apply_overrides(
        C.Config(),
        ["sampling.num_fine=64", "optim.lr=3e-3", "field.viewdirs=true", "sampling.rule=linear"],
    )
    assert cfg.sampling.num_fine == 64 and cfg.optim.lr == 3e-3
    assert cfg.field.viewdirs is True and cfg.sampling.rule == "linear"


def test_unknown_key_names_it_and_suggests():
    with pytest.raises(C.ConfigError, match=r"sampling.num_fien.*did you mean 'num_fine'"):
        C.apply_overrides(C.Config(), ["sampling.num_fien=3"])
    with pytest.raises(C.ConfigError, match=r"unknown section \[sampling_\].*'sampling'"):
        C.from_dict({"sampling_": {"num_fine": 3}})


def test_out_of_range_and_wrong_type():
    with pytest.raises(C.ConfigError, match=r"out of range; allowed: 1 <= value <= 4096"):
        C.apply_overrides(C.Config(), ["sampling.num_samples=0"])
    with pytest.raises(C.ConfigError, match="expected an integer"):
        C.apply_overrides(C.Config(), ["train.steps=1.5"])
    with pytest.raises(C.ConfigError, match=r"allowed: \"constant\", \"linear\""):
        C.apply_overrides(C.Config(), ["sampling.rule=cubic"])
    with pytest.raises(C.ConfigError, match="section.key=value"):
        C.apply_overrides(C.Config(), ["num_fine=3"])


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(C.ConfigError, match="not found"):
        C.load(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[train\nsteps = 3")
    with pytest.raises(C.ConfigError, match="not valid TOML"):
        C.load(bad)


def test_roundtrip_through_toml(tmp_path):
    cfg = C.apply_overrides(
        C.Config(), ["train.steps=7", "field.viewdirs=false", "scene.file=x.toml"]
    )
    p = tmp_path / "c.toml"
    p.write_text(C.to_toml(cfg))
    assert C.load(p) == cfg
