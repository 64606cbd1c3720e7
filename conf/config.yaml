# ssr-synth: certified controller synthesis. Every knob is documented in README.md.
defaults:
  - base_config
  - system: linear        # the case study: model, specification, grid, ε2 (and solver choices)
  - _self_

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  callbacks:
    summary:
      _target_: ssr_torch.sweep.SummaryCallback
