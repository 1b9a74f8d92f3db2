"""Build a test project in process, as `doughbuild build` does, and see what was built."""

from doughbuild.cli import Project
from doughbuild.run import SyncExecutor, build


def run(path, sets=(), episodes=None):
    proj = Project(path, episodes, list(sets))
    res = build(proj.planner(), SyncExecutor())
    proj.statcache.save()
    return res, proj


def built(res):
    return {(d.stage, d.partition) for d in res.built}
