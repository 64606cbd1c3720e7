# ssr-synth: certified controller synthesis. Every knob: ssr-synth --help, docs/configuration.md.
defaults:
  - base_config
  - certificate: ssr      # ssr, imdp or best (a case study may choose another: see its file)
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
    name: app       # the run's log is app.log, whichever script started it
  callbacks:
    summary:
      _target_: ssr_torch.app.sweep.SummaryCallback
