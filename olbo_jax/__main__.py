"""``python -m olbo_jax`` is the ``olbo`` command."""

from olbo_jax.cli import main

raise SystemExit(main())
