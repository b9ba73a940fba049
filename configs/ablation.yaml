# Paper's 2x2 ablation (SPEC §6): preview x offset-free, N = 30 seeds.
# Seeds are paired: variant k and variant j see the same noise streams for each seed.
#   mcengine sweep configs/ablation.yaml
study: ablation
plant: {dof: 1}
controllers: [neither, preview_only, offset_free_only, full]
seeds: {start: 0, count: 30}
backend: jax
