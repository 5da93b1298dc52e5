"""benchmarks/device_tree.sh: the slim checkout a device call can take, and the way back, on a throwaway repo."""
import shutil
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True).stdout.strip()


def make_repo(root: Path) -> Path:
    repo = root / "repo"
    (repo / "benchmarks").mkdir(parents=True)
    shutil.copy(REPO / "benchmarks" / "device_tree.sh", repo / "benchmarks")
    shutil.copy(REPO / ".gitignore", repo / ".gitignore")
    for f in ("models/reference/big.safetensors", "models/release/current/model.onnx", "models/registry.py",
              "optimize/trainer.py"):
        (repo / f).parent.mkdir(parents=True, exist_ok=True)
        (repo / f).write_text(f)
    git(repo, "init", "-q", "-b", "main")
    git(repo, "add", "-A")
    git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "init")
    return repo


def fer(root: Path) -> Path:
    for sub in ("train/happy", "test/happy"):
        (root / "fer2013" / sub).mkdir(parents=True)
        (root / "fer2013" / sub / "a.jpg").write_bytes(b"x" * 100)
    return root / "fer2013"


def run(repo: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    e = {"PATH": "/usr/bin:/bin", "HOME": str(repo.parent), "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t",
         "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@t", **env}
    return subprocess.run(["bash", "benchmarks/device_tree.sh", *args], cwd=repo, env=e, capture_output=True,
                          text=True)


def test_slim_leaves_the_checkpoints_out_and_restore_brings_them_back(tmp_path):
    repo, data = make_repo(tmp_path), fer(tmp_path)
    head = git(repo, "rev-parse", "HEAD")
    r = run(repo, "slim", FER2013_DIR=str(data))
    assert r.returncode == 0, r.stderr
    assert git(repo, "rev-parse", "HEAD^") == head  # the slim commit's parent is the branch's HEAD
    assert subprocess.run(["git", "-C", str(repo), "symbolic-ref", "-q", "HEAD"]).returncode != 0  # detached
    tracked = git(repo, "ls-files").splitlines()
    assert "models/registry.py" in tracked and "optimize/trainer.py" in tracked
    assert not any(f.startswith(("models/reference/", "models/release/")) for f in tracked)
    assert not (repo / "models/reference/big.safetensors").exists()
    tar = subprocess.run(["tar", "tf", str(repo / ".gpu/fer2013.tar")], capture_output=True, text=True).stdout
    assert "fer2013/train/happy/a.jpg" in tar and "fer2013/test/happy/a.jpg" in tar
    assert git(repo, "status", "--porcelain") == ""  # .gpu/ is ignored: it travels only when a call carries it
    assert run(repo, "slim", FER2013_DIR=str(data)).returncode == 2  # already slim: refused
    r = run(repo, "restore")
    assert r.returncode == 0, r.stderr
    assert git(repo, "symbolic-ref", "--short", "HEAD") == "main" and git(repo, "rev-parse", "HEAD") == head
    assert (repo / "models/reference/big.safetensors").read_text() == "models/reference/big.safetensors"
    assert not (repo / ".gpu/fer2013.tar").exists()


def test_slim_refuses_a_dirty_tree_or_missing_data_and_changes_nothing(tmp_path):
    repo, data = make_repo(tmp_path), fer(tmp_path)
    head = git(repo, "rev-parse", "HEAD")
    r = run(repo, "slim", FER2013_DIR=str(tmp_path / "nowhere"))
    assert r.returncode == 2 and "no train/ and test/" in r.stderr
    (repo / "optimize/trainer.py").write_text("changed")
    r = run(repo, "slim", FER2013_DIR=str(data))
    assert r.returncode == 2 and "commit them first" in r.stderr
    assert git(repo, "symbolic-ref", "--short", "HEAD") == "main" and git(repo, "rev-parse", "HEAD") == head
    assert run(repo, "restore").returncode == 2
