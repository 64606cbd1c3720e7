"""Entry point of the synthesis app: ``python experiments/synthesize.py [hydra overrides]``.

Same app as the ``ssr-synth`` console script; with no arguments it runs the linear case study.
"""

from ssr_torch.app.synth import main

if __name__ == "__main__":
    main()
