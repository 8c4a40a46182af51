from piezod.panel.cli import main

raise SystemExit(main())
