"""The live run's set-up as docs/stimuli.md gives it ("Running a study on HEMVIP"), without
HEMVIP itself: a plain ``git clone`` (the other branches as ``origin/<branch>`` only) and
``HEMVIP_VIMEO_PLAYER`` set to the folder where ``npm install @vimeo/player`` ran are both
taken (issue 33: both were refused, the tier failed twice before it passed)."""

import subprocess

import pytest

from tests.hemvip import live

NEEDED = ("main.py", "index.html", "startup.js", "tools/export_data.py")


def _git(*args, cwd):
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@example.org", *args], cwd=cwd, check=True,
                   capture_output=True)


@pytest.fixture
def plain_clone(tmp_path):
    """A repository with master, genea2022 and genea2023 (a file per branch naming it), and a
    plain clone of it: the clone has master checked out and origin/genea2022, origin/genea2023."""
    origin = tmp_path / "origin"
    origin.mkdir()
    _git("init", "-q", "-b", "master", cwd=origin)
    for name in NEEDED:
        (origin / name).parent.mkdir(parents=True, exist_ok=True)
        (origin / name).write_text(f"# {name}\n")
    _git("add", ".", cwd=origin)
    _git("commit", "-q", "-m", "master", cwd=origin)
    for branch in ("genea2022", "genea2023"):
        _git("checkout", "-q", "-b", branch, "master", cwd=origin)
        (origin / "branch.txt").write_text(branch)
        _git("add", ".", cwd=origin)
        _git("commit", "-q", "-m", branch, cwd=origin)
    _git("checkout", "-q", "master", cwd=origin)
    clone = tmp_path / "hemvip"
    _git("clone", "-q", str(origin), str(clone), cwd=tmp_path)
    return origin, clone


def test_a_plain_clone_gives_every_branch(plain_clone, tmp_path):
    origin, clone = plain_clone
    local = subprocess.run(["git", "-C", str(clone), "branch", "--list"], capture_output=True, text=True).stdout
    assert "genea2023" not in local  # only origin/genea2023, as `git clone` leaves it
    commits = live.branch_commits(clone)
    expected = {b: subprocess.run(["git", "-C", str(origin), "rev-parse", b], capture_output=True,
                                  text=True).stdout.strip() for b in live.BRANCHES}
    assert commits == expected
    tree = live.export_branch(clone, "genea2023", tmp_path / "tree")
    assert (tree / "branch.txt").read_text() == "genea2023"


def test_a_clone_without_the_branch_names_the_command_that_fetches_it(plain_clone, tmp_path):
    _origin, clone = plain_clone
    with pytest.raises(live.LiveError, match=r"no branch 'genea2024', neither local nor origin/genea2024 "
                                             r"\(git -C .* fetch origin genea2024\)"):
        live.branch_commits(clone, ("master", "genea2024"))


@pytest.mark.parametrize("given", ["npm folder", "package folder", "file"])
def test_the_vimeo_player_in_each_form(tmp_path, monkeypatch, given):
    npm = tmp_path / "npm"
    player = npm / "node_modules" / "@vimeo" / "player" / "dist" / "player.js"
    player.parent.mkdir(parents=True)
    player.write_text("/* @vimeo/player */")
    where = {"npm folder": npm, "package folder": player.parent.parent, "file": player}[given]
    monkeypatch.setenv("HEMVIP_VIMEO_PLAYER", str(where))
    assert live.player_js_path() == player
    monkeypatch.setenv("HEMVIP_VIMEO_PLAYER", str(tmp_path))
    with pytest.raises(live.LiveError, match="no @vimeo/player dist/player.js there"):
        live.player_js_path()
