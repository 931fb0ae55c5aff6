"""The paper's tables: rows from the bundle folder, the named episode sets, the command that
reproduces a table, and its section of docs/RESULTS.md."""

import pytest

import bicpo_wbc.tables as tables
from bicpo_wbc.evaluate import SEED_SETS, Method, seed_set


def test_the_tables_run_on_a_named_seed_set_the_test_set_by_default(capsys, monkeypatch, tmp_path):
    with pytest.raises(SystemExit) as exit_:
        tables.main(["--seeds", "val", "--tables", "1"])
    assert exit_.value.code == 2 and "invalid choice: 'val'" in capsys.readouterr().err
    seen, stores = [], []

    def evaluate_settings(settings, **kwargs):
        seen.append(kwargs["seed"])
        stores.append(kwargs["store"])
        return []

    monkeypatch.setattr(tables, "evaluate_settings", evaluate_settings)
    monkeypatch.setattr(tables, "plot_handoffs", lambda results, path, pairs: path)
    monkeypatch.setattr(tables, "single_threaded", lambda: None)
    for seeds in ("dev", "test"):
        markdown = tables.run_table(1, "panda", tmp_path, episodes=3, seeds=seeds, figures=tmp_path)
        assert f"Command: `python -m bicpo_wbc.tables --tables 1 --bundles {tmp_path} --episodes 3 --seeds {seeds} " \
               "--robot panda`" in markdown  # fmt: skip
        assert f"seeds ({seed_set(seeds)}, 0..2)" in markdown
    assert seen == [SEED_SETS["dev"], SEED_SETS["test"]]
    tables.main(["--tables", "1", "--bundles", str(tmp_path), "--results", str(tmp_path / "RESULTS.md")])
    assert seen[-1] == SEED_SETS["test"] and stores[-1] is None
    assert "--seeds test" in (tmp_path / "RESULTS.md").read_text()
    tables.main(["--tables", "1", "--bundles", str(tmp_path), "--results", str(tmp_path / "RESULTS.md"),
                 "--store", str(tmp_path / "episodes")])  # fmt: skip
    assert stores[-1].folder == tmp_path / "episodes" and (tmp_path / "episodes").is_dir()


def test_a_row_names_its_merge_and_candidates_or_takes_the_defaults(tmp_path):
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "bundle.json").write_text("{}")
    rows = (("plain", "a"), ("blended", "a", "blend"), ("best of 8", "b", "replace", 8), ("absent", "c"))
    present, missing = tables._methods(tmp_path, rows, sampling_steps=1)
    assert present == [
        Method("plain", tmp_path / "a", "replace", 1, best_of=1),
        Method("blended", tmp_path / "a", "blend", 1, best_of=1),
        Method("best of 8", tmp_path / "b", "replace", 1, best_of=8),
    ]
    assert missing == ["absent (c)"]


def test_a_section_replaces_its_own_markers_and_keeps_the_rest(tmp_path):
    path = tmp_path / "RESULTS.md"
    path.write_text("# Results\n\nhand-written\n")
    tables.write_section(path, "panda:1", "first")
    tables.write_section(path, "panda:1", "second")
    tables.write_section(path, "aloha:5", "other")
    content = path.read_text()
    assert "hand-written" in content and "second" in content and "first" not in content
    assert content.index("second") < content.index("other")
