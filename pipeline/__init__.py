"""Self-supervised ball detection for NAO robots: a staged, reproducible pipeline.

Data flows one way: robot logs -> frames store -> pseudo-labels -> patches -> splits ->
pretext / MAML pretraining -> fine-tuning -> evaluation -> deployable model.
Each stage is a ``python -m pipeline COMMAND`` that DVC runs (see ``dvc.yaml``).
"""

__version__ = "0.1.0"
