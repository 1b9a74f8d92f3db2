"""Processing steps. Each stage is a plain function of typed inputs and a pydantic
parameter model, returning named arrays; see README "Writing a stage".

Nothing in this package imports the engine (doughbuild.config/keys/store/plan/run)."""
