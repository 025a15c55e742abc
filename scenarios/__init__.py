"""Closed-loop GPS-denied scenarios: the TOML schema and loader, the world builder, fix sources,
the runner, reports, sweeps and the `orthonav` CLI. Submodules are imported on use, so
`import scenarios` stays light:

    from orthonav.scenarios.loader import load_scenario
    from orthonav.scenarios.runner import run
    from orthonav.scenarios.report import write_outputs
    s = load_scenario("demo", ["duration_s=60"])      # a shipped name or a TOML path, --set overrides
    result = run(s, "runs/x")                          # the closed loop; records runs/x/flight.mcap
    metrics = write_outputs(result, "runs/x")          # metrics.json, report.md + plots, flight.rrd
"""
