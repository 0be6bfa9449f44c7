"""Reading studies: runs as records (:mod:`~cmde.studies.runs`), the report's tables
(:mod:`~cmde.studies.tables`), the regime study's arithmetic and tables
(:mod:`~cmde.studies.regime`, :mod:`~cmde.studies.regime_tables`) and the report that chooses
them by what the runs vary (:mod:`~cmde.studies.report`, ``cmde-report``)."""
