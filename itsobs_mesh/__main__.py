"""``python -m itsobs_mesh`` runs the command-line interface."""

from itsobs_mesh.cli import main

raise SystemExit(main())
