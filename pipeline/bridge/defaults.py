"""The method's default choices, in one place that imports nothing heavy, so that the CLI's
--help can show them without loading torch. Why each is the default: README, "Baselines
that train" (every one measured against the others at the demo's budget)."""

VELOCITY = "target"      # BRIDGeR's network predicts the target action â1 (pipeline/bridge/losses.py)
TIMES = "uniform"        # BRIDGeR's training times t ~ U(0, 1) (the alternative: "beta", uniform in β(t))
SAMPLER = "jump"         # the interpolant's DDIM update (pipeline/bridge/samplers.py: jump_sample)
PREDICTION = "sample"    # DDIM's network predicts the clean chunk x0 (pipeline/bridge/ddim.py)
SPACING = "trailing"     # DDIM's timesteps start at t = T − 1
