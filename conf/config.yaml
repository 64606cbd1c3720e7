# ssr-synth: certified controller synthesis. Every knob is documented in README.md.
defaults:
  - base_config
  - system: linear        # the case study: model, specification, grid and ε2
  - solver: default
  - tracking: default
  - _self_

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
