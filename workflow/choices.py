"""The ``--model`` names and defaults of ``workflow run``, importable without numpy.

``workflow.cmd_run`` builds its options from these as the command starts; a module that loads
numpy here would delay the start of the workers' fork server (``workflow.workerstart``) by as long
(``workflow.plan``, which imports numpy and the stages, had held it back 0.08 s).
"""

#: ``--model`` names of the light-basis representations (``workflow.lightstages``)
LIGHT_MODELS = ("auto", "lightpca", "rbf", "ptm", "hsh2", "hsh3")
#: ``--model`` names of the paper's reflectance model plus residual PCA (``workflow.stages``)
PAPER_MODELS = ("paper", "diffuse")
#: every ``--model`` name of ``workflow run``, in the order the CLI and the evaluation list them
MODELS = LIGHT_MODELS + PAPER_MODELS
#: ``--search`` names of the paper family's per-pixel search (``paintlight._kernel.SEARCHES``), the
#: default first
SEARCHES = ("fast", "thorough")
#: ``--max-bytes-per-pixel`` default: the budget ``auto`` chooses within
DEFAULT_MAX_BYTES = 16.0
