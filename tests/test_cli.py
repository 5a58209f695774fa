"""The command's error handling: one line on stderr and an exit code, never a traceback."""

from __future__ import annotations

from textmesh4d.cli import main


def test_help_lists_the_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for command in ("mesh-info", "convert", "view", "demo", "fit", "models", "generate", "animate"):
        assert command in out


def test_usage_error_is_reported_without_traceback(capsys):
    code = main(["mesh-info"])
    err = capsys.readouterr().err
    assert code == 2
    assert "Missing argument" in err and "Traceback" not in err


def test_unknown_option(capsys):
    assert main(["--no-such-option"]) == 2
    assert "No such option" in capsys.readouterr().err


def test_project_error_is_one_line(capsys, tmp_path):
    code = main(["mesh-info", str(tmp_path / "missing.obj")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: ") and err.count("\n") == 1


def test_warnings_print_as_one_line(capsys, monkeypatch):
    import warnings

    import typer

    import textmesh4d.cli as cli

    tiny = typer.Typer()

    @tiny.command()
    def repair() -> None:
        warnings.warn("3 degenerate faces removed", stacklevel=1)

    @tiny.command()
    def other() -> None:
        pass

    monkeypatch.setattr(cli, "app", tiny)
    assert main(["repair"]) == 0
    assert capsys.readouterr().err == "warning: 3 degenerate faces removed\n"
    assert warnings.showwarning is not cli._show_warning  # restored after the command
