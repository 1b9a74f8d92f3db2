"""Helper modules the stages share. A stage module imports these and `doughbuild.stage`,
never another stage module, so editing one stage re-keys only the stages that use it."""
