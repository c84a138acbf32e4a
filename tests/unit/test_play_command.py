"""`arforcing play` on the command line: registered, and without its optional extra it says what to install."""

import sys

from arforcing.cli import build_parser, main

ARGS = ["play", "--checkpoint", "RUN", "--data", "ROOT", "--dataset", "world_office"]


def test_play_is_a_command_with_local_defaults():
    parser = build_parser()
    args = parser.parse_args(ARGS)
    assert args.command == "play" and args.host == "127.0.0.1" and args.port == 8000 and args.world_metrics is None
    assert "play" in parser.format_help()


def test_without_the_web_extra_the_command_names_what_to_install(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "uvicorn", None)  # `import uvicorn` now raises ImportError
    assert main(ARGS) == 2
    err = capsys.readouterr().err
    assert "uvicorn" in err and "pip install 'arforcing[play]'" in err
    assert "starlette" not in err.split("needs")[1].split("which")[0]  # only what is missing is named


def test_the_command_opens_a_session_and_serves_it(monkeypatch, tmp_path):
    """The arguments reach `open_session` and `serve` (the server itself is tested in the browser test)."""
    import arforcing.play.server as server
    import arforcing.play.setup as setup

    seen = {}
    monkeypatch.setattr(setup, "open_session", lambda *a, **kw: seen.update(open=(a, kw)) or "SESSION")
    monkeypatch.setattr(server, "serve", lambda session, host, port, on_ready: seen.update(serve=(session, host, port)))
    assert main(ARGS + ["--port", "0", "--world-metrics", str(tmp_path), "--cost", "latent"]) == 0
    (checkpoint, root, dataset), kw = seen["open"]
    assert (checkpoint, str(root), dataset) == ("RUN", "ROOT", "world_office") and kw["world_metrics"] == str(tmp_path)
    assert kw["settings"].plan_cost == "latent" and kw["settings"].steps == "trailing2" and kw["settings"].clip_denoised
    assert seen["serve"] == ("SESSION", "127.0.0.1", 0)
    assert main(ARGS + ["--port", "70000"]) == 2
