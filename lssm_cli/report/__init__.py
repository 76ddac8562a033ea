"""Reports: one self-contained HTML page of datasets, models, policies, exploration runs
and ``lssm train`` run folders, side by side where several of a kind are given
(``build.build_report``, ``build.write_report``). Sections gather what ``lssm info`` and
``lssm evaluate`` give (``sections``), comparisons rank them (``compare``), figures are
embedded as SVG or PNG (``figures``); the budgets are ``settings.ReportParams``."""
