"""The app layer: the composed hydra configuration, the ``ssr-synth`` run and its result files,
the command-line tools. It builds the library's objects from a config and writes what they
return; the library (everything outside ``ssr_torch.app``) never imports it.

* :mod:`~ssr_torch.app.config`: the structured config (schema from the options classes) and
  the checks of overrides;
* :mod:`~ssr_torch.app.builders`: config → :class:`ssr_torch.Problem`, the certificate
  method, the system, Θ;
* :mod:`~ssr_torch.app.runner`: one run (:func:`run`): synthesis, the Monte Carlo check, the
  files of the run directory;
* :mod:`~ssr_torch.app.results`, :mod:`~ssr_torch.app.tracking`: the files written atomically,
  the figures and the rerun recording;
* :mod:`~ssr_torch.app.sweep`: the summary of a multirun;
* the commands: :mod:`~ssr_torch.app.synth` (``ssr-synth``), :mod:`~ssr_torch.app.validate`
  (``ssr-validate``), :mod:`~ssr_torch.app.export` (``ssr-export``),
  :mod:`~ssr_torch.app.learn` (``ssr-learn``).
"""
