"""Build a test project in process, as `doughbuild build` does, and see what was built."""

from doughbuild.cli import Project
from doughbuild.executors import SyncExecutor
from doughbuild.run import build


def run(path, sets=(), episodes=None):
    proj = Project(path, episodes, list(sets))
    res = build(proj.planner(), SyncExecutor())
    proj.statcache.save()
    return res, proj


def built(res):
    return {(d.stage, d.partition) for d in res.built}
