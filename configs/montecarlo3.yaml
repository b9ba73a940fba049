# Paper Appendix 3-DOF Monte Carlo (SPEC §6): hard octagon, N = 30 seeds.
#   mcengine sweep configs/montecarlo3.yaml
study: montecarlo3
plant: {dof: 3}
controllers: [coupled_hard]
seeds: {start: 0, count: 30}
backend: jax
