"""Config: TOML onto frozen dataclasses, overrides, and errors that say what is allowed."""

import dataclasses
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


# ----------------------------------------------------------------------------- one source of defaults


def test_config_is_the_main_job():
    # configs/default.toml sets no key: Config() is the main job, nothing else is.
    assert C.load(ROOT / "configs/default.toml") == C.Config()
    cfg = C.Config()
    assert cfg.field.encoding == "hashgrid" and cfg.sampling.num_samples == 32
    assert cfg.sampling.skip == "auto" and cfg.train.steps == 2500
    assert cfg.train.eval_every_seconds == 2.5 and cfg.field.viewdirs == "auto"


def _default_scene():
    from nerfvol.scenes import load_scene

    return load_scene(ROOT / "synthetic_scenes/default.toml")


def test_every_shipped_config_resolves_without_unused_keys():
    from nerfvol.resolve import resolve

    scene = _default_scene()
    for p in sorted((ROOT / "configs").glob("*.toml")):
        resolve(C.load(p), scene)  # no ConfigError: every key in them takes effect


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["field.depth=6"], r"field.depth = 6 has no effect with field.encoding = 'hashgrid'"),
        (["field.num_freqs=8"], r"field.num_freqs = 8 has no effect .*only 'frequency'"),
        (
            ["field.encoding=frequency", "field.grid_levels=8"],
            r"field.grid_levels = 8 has no effect with field.encoding = 'frequency'",
        ),
        (["sampling.skip=none", "sampling.grid_resolution=64"], r'grid_resolution .*"none"'),
        (
            ["sampling.rule=linear", "sampling.skip_candidates=256"],
            r"skip_candidates = 256 has no effect: .*needs box bounds",
        ),
        (["sampling.num_fine=8", "sampling.grid_warmup=0"], r"grid_warmup = 0 has no effect"),
        (["field.num_dir_freqs=6"], r"num_dir_freqs = 6 has no effect: .*no view-direction"),
        (["field.viewdirs=false", "field.num_dir_freqs=2"], r"num_dir_freqs = 2 has no effect"),
    ],
)
def test_a_key_without_effect_is_an_error_that_says_why(overrides, match):
    from nerfvol.resolve import resolve

    with pytest.raises(C.ConfigError, match=match):
        resolve(C.apply_overrides(C.Config(), overrides), _default_scene())


def test_keys_that_take_effect_pass_and_defaults_never_count():
    from nerfvol.resolve import resolve

    scene = _default_scene()
    ok = [
        ["field.grid_levels=3", "sampling.grid_resolution=16"],  # the grid field, skipping
        ["field.encoding=frequency", "field.depth=3", "field.num_freqs=4"],
        ["field.viewdirs=true", "field.num_dir_freqs=2"],
        ["sampling.skip=none", "field.depth=4", "sampling.grid_resolution=32"],  # = defaults
    ]
    for overrides in ok:
        resolve(C.apply_overrides(C.Config(), overrides), scene)
    # Two problems: both are named, in one line.
    with pytest.raises(C.ConfigError, match=r"field.depth = 2 .*; field.num_freqs = 2"):
        resolve(C.apply_overrides(C.Config(), ["field.depth=2", "field.num_freqs=2"]), scene)


def test_a_run_folders_config_with_every_key_written_resolves(tmp_path):
    # to_toml writes every key (unused ones at their defaults): reading it back must pass.
    from nerfvol.resolve import resolve

    scene = _default_scene()
    for name in ("default.toml", "quick.toml", "accurate.toml"):
        cfg = C.load(ROOT / "configs" / name)
        _, fcfg = resolve(cfg, scene)
        path = tmp_path / name
        path.write_text(C.to_toml(dataclasses.replace(cfg, field=fcfg)))
        resolve(C.load(path), scene)


def test_a_run_folder_of_an_earlier_version_resolves(tmp_path):
    # Before the main job's grid was sized by the data, a frequency run wrote grid_levels = 4
    # and grid_max_res = 64 (FieldConfig's own defaults) into its config.toml: still no error.
    from nerfvol.resolve import resolve

    cfg = C.apply_overrides(
        C.load(ROOT / "configs/accurate.toml"), ["field.grid_levels=4", "field.grid_max_res=64"]
    )
    resolve(cfg, _default_scene())
    with pytest.raises(C.ConfigError, match="grid_levels = 5"):
        resolve(C.apply_overrides(cfg, ["field.grid_levels=5"]), _default_scene())


def test_presets_state_only_what_differs_from_the_main_job():
    # Every key a file in configs/ sets changes the main job's value; hashgrid.toml spells its
    # [field] out on purpose (its comment says so).
    import tomllib

    spelled_out = {("hashgrid.toml", "field")}
    base = C.to_dict(C.Config())
    for p in sorted((ROOT / "configs").glob("*.toml")):
        loaded = C.to_dict(C.load(p))
        for section, values in tomllib.loads(p.read_text()).items():
            if (p.name, section) in spelled_out:
                continue
            same = [k for k in values if loaded[section][k] == base[section][k]]
            assert not same, f"{p.name} [{section}] repeats the main job's {same}"
