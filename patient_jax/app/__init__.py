"""The entry points: the command line (`app.cli`), the quickstart (`app.quickstart`), the
demo and the synthetic-data commands (`app.demo`), one-frame predict and isocenter
(`app.frame`) and the experiment driver (`app.reproduce`). The top of the import order."""
