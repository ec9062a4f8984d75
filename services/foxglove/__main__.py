from services.foxglove.service import main

raise SystemExit(main())
