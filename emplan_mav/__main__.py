from emplan_mav.cli import main

raise SystemExit(main())
