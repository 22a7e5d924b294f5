from dozervision.cli import main

raise SystemExit(main())
