from medpnet import progress


def test_progress_is_silent_when_not_a_tty(capsys):
    # pytest captures stderr, so it is not a terminal: nothing may be drawn.
    assert not progress.enabled()
    assert list(progress.track(range(5), "work")) == [0, 1, 2, 3, 4]
    with progress.bar("work", 3) as advance:
        advance(3)
    captured = capsys.readouterr()
    assert captured.err == "" and captured.out == ""


def test_quiet_wins():
    assert not progress.enabled(quiet=True)
