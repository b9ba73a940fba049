# Table I's scenario with a user's controller beside two built-in ones (same seeds, metrics).
study: table1_plugin
controllers: [impedance, preview_mpc, "predictive_pd:FAMILY"]
seeds: {start: 0, count: 1}
