from trajgen.cli import main

raise SystemExit(main())
