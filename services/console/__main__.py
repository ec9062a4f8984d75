from services.console.service import main

raise SystemExit(main())
