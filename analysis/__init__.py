"""Analysis of runs, simulated or real: the run metrics (`analysis.metrics`) and the thesis's
figures (`analysis.figures`), shared by the experiment runner, the live run, `lab report` and
the control bench. Nothing here simulates, touches the bus or reads a recording."""
