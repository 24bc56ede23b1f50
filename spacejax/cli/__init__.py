"""Command-line tools: ``python -m spacejax.paper`` (:mod:`spacejax.cli.paper`),
``python -m spacejax.sweep`` (:mod:`spacejax.cli.sweep`) and what they share
(:mod:`spacejax.cli.common`)."""
