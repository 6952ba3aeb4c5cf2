# A stage's code deps are its script and the import closure of the script: every module it
# may import, at any depth, with its packages and their package data. tests/test_dvc_deps.py
# computes the closure and fails when a dep misses part of it, so an edit to any code a stage
# runs reruns the stage. A directory stands for a package only when the closure holds all of
# it; otherwise the files are listed, so that, for example, an edit to dataset/steps.py does
# not relabel. config.py loads no CasADi: a stage that does not label reaches no psv/ solver code.
stages:
  # The active profile and its results directory, checked first: a run whose `reports` is not
  # its profile's stops here, before DVC removes any output under `reports` (docs/paper_profile.md).
  profile:
    cmd: python stages/profile.py
    deps:
      - stages/profile.py
      - src/step_viability/__init__.py
      - src/step_viability/command_line.py
      - src/step_viability/compute/params.py
      - src/step_viability/config.py
      - src/step_viability/dataset/params.py
      - src/step_viability/dataset/schema.py
      - src/step_viability/features/params.py
      - src/step_viability/features/windows.py
      - src/step_viability/modeling/params.py
      - src/step_viability/paths.py
      - src/step_viability/psv/channels.py
      - src/step_viability/psv/params.py
      - src/step_viability/section.py
      - src/step_viability/serving/params.py
      - src/step_viability/workspace.py
    params:
      - profile
      - reports
      - profiles.${profile}
    outs:
      - data/profile.json

  conditions:
    cmd: python stages/conditions.py
    deps:
      - stages/conditions.py
      - src/step_viability/__init__.py
      - src/step_viability/command_line.py
      - src/step_viability/compute/params.py
      - src/step_viability/config.py
      - src/step_viability/dataset/filters.py
      - src/step_viability/dataset/grid.py
      - src/step_viability/dataset/params.py
      - src/step_viability/dataset/pool.py
      - src/step_viability/dataset/schema.py
      - src/step_viability/features/params.py
      - src/step_viability/features/windows.py
      - src/step_viability/modeling/params.py
      - src/step_viability/paths.py
      - src/step_viability/psv/capture_point.py
      - src/step_viability/psv/channels.py
      - src/step_viability/psv/domain.py
      - src/step_viability/psv/params.py
      - src/step_viability/robot/model.py
      - src/step_viability/robot/parameters.py
      - src/step_viability/section.py
      - src/step_viability/serving/params.py
      - src/step_viability/tracking
      - src/step_viability/workspace.py
      - data/profile.json
    params:
      - dataset.grid
      - dataset.filters
      - psv.step_duration       # the step limits the filters share with the PSV problem
      - psv.max_step_length
      - psv.min_com_height
    outs:
      - data/conditions.parquet
      - ${reports}/runs/conditions.json
    metrics:
      - ${reports}/dataset/conditions.json:
          cache: false

  # The warm-start library of the PSV search (psv.warm_start_library, psv.outside_start_library; both null: an empty one).
  library:
    cmd: python stages/library.py
    deps:
      - stages/library.py
      - src/step_viability/__init__.py
      - src/step_viability/command_line.py
      - src/step_viability/compute/executor.py
      - src/step_viability/compute/faults.py
      - src/step_viability/compute/params.py
      - src/step_viability/compute/shards.py
      - src/step_viability/config.py
      - src/step_viability/dataset/filters.py
      - src/step_viability/dataset/grid.py
      - src/step_viability/dataset/label_run.py
      - src/step_viability/dataset/labelling.py
      - src/step_viability/dataset/params.py
      - src/step_viability/dataset/pool.py
      - src/step_viability/dataset/sampling.py
      - src/step_viability/dataset/schema.py
      - src/step_viability/dataset/selection.py
      - src/step_viability/digest.py
      - src/step_viability/features/params.py
      - src/step_viability/features/windows.py
      - src/step_viability/modeling/params.py
      - src/step_viability/paths.py
      - src/step_viability/psv
      - src/step_viability/robot
      - src/step_viability/section.py
      - src/step_viability/serving/params.py
      - src/step_viability/stats.py
      - src/step_viability/tracking
      - src/step_viability/workspace.py
      - data/conditions.parquet
    params:
      - psv
      - profile
      - profiles.${profile}
      - dataset.seed
    outs:
      - data/psv_library/shards:
          persist: true
          cache: false
      - data/psv_library.parquet
      - ${reports}/runs/library.json
    metrics:
      - ${reports}/dataset/library.json:
          cache: false

  label:
    cmd: python stages/label.py
    deps:
      - stages/label.py
      - src/step_viability/__init__.py
      - src/step_viability/command_line.py
      - src/step_viability/compute/executor.py
      - src/step_viability/compute/faults.py
      - src/step_viability/compute/params.py
      - src/step_viability/compute/shards.py
      - src/step_viability/config.py
      - src/step_viability/dataset/filters.py
      - src/step_viability/dataset/grid.py
      - src/step_viability/dataset/label_run.py
      - src/step_viability/dataset/labelling.py
      - src/step_viability/dataset/params.py
      - src/step_viability/dataset/pool.py
      - src/step_viability/dataset/sampling.py
      - src/step_viability/dataset/schema.py
      - src/step_viability/dataset/selection.py
      - src/step_viability/digest.py
      - src/step_viability/features/params.py
      - src/step_viability/features/windows.py
      - src/step_viability/modeling/params.py
      - src/step_viability/paths.py
      - src/step_viability/psv
      - src/step_viability/robot
      - src/step_viability/section.py
      - src/step_viability/serving/params.py
      - src/step_viability/stats.py
      - src/step_viability/tracking
      - src/step_viability/workspace.py
      - data/conditions.parquet
      - data/psv_library.parquet
    params:
      - psv
      - profile
      - profiles.${profile}
      - dataset.label_sampling
      - dataset.balance
      - dataset.coverage_bins
      - dataset.seed
    outs:
      - data/labels/shards:
          persist: true
          cache: false
      - data/labels/timing.parquet:   # wall times: not deterministic, so not cached
          cache: false
      - data/labels.parquet
      - ${reports}/runs/label.json
      - ${reports}/dataset/solver_time.json:
          cache: false
      - ${reports}/dataset/solver_time.png:
          cache: false
    metrics:
      - ${reports}/dataset/labels.json:
          cache: false

  balance:
    cmd: python stages/balance.py
    deps:
      - stages/balance.py
      - src/step_viability/__init__.py
      - src/step_viability/command_line.py
      - src/step_viability/compute/executor.py
      - src/step_viability/compute/faults.py
      - src/step_viability/compute/params.py
      - src/step_viability/compute/shards.py
      - src/step_viability/config.py
      - src/step_viability/dataset/filters.py
      - src/step_viability/dataset/grid.py
      - src/step_viability/dataset/label_run.py
      - src/step_viability/dataset/labelling.py
      - src/step_viability/dataset/params.py
      - src/step_viability/dataset/pool.py
      - src/step_viability/dataset/sampling.py
      - src/step_viability/dataset/schema.py
      - src/step_viability/dataset/selection.py
      - src/step_viability/dataset/steps.py
      - src/step_viability/digest.py
      - src/step_viability/features/params.py
      - src/step_viability/features/windows.py
      - src/step_viability/modeling/params.py
      - src/step_viability/paths.py
      - src/step_viability/psv
      - src/step_viability/robot
      - src/step_viability/section.py
      - src/step_viability/serving/params.py
      - src/step_viability/stats.py
      - src/step_viability/tracking
      - src/step_viability/workspace.py
      - data/labels.parquet
      - data/conditions.parquet
    params:
      - profile
      - profiles.${profile}
      - dataset.balance
      - dataset.coverage_bins
      - dataset.seed
    outs:
      - data/steps.parquet
      - ${reports}/runs/balance.json
    metrics:
      - ${reports}/dataset/balance.json:
          cache: false

  # One branch per family of params.yaml features.families (featurize@statistical, ...): editing
  # a family changes only its own params key, so only its branch reruns.
  featurize:
    foreach: ${features.families}
    do:
      cmd: python stages/featurize.py --family ${key}
      deps:
        - data/steps.parquet
        - stages/featurize.py
        - src/step_viability/__init__.py
        - src/step_viability/command_line.py
        - src/step_viability/compute/params.py
        - src/step_viability/config.py
        - src/step_viability/dataset/params.py
        - src/step_viability/dataset/schema.py
        - src/step_viability/features/_common.py
        - src/step_viability/features/advanced.py
        - src/step_viability/features/extract.py
        - src/step_viability/features/params.py
        - src/step_viability/features/registry.py
        - src/step_viability/features/statistical.py
        - src/step_viability/features/table.py
        - src/step_viability/features/temporal.py
        - src/step_viability/features/windows.py
        - src/step_viability/modeling/params.py
        - src/step_viability/paths.py
        - src/step_viability/psv/channels.py
        - src/step_viability/psv/params.py
        - src/step_viability/section.py
        - src/step_viability/serving/params.py
        - src/step_viability/tracking
        - src/step_viability/workspace.py
      params:
        - features.series
        - features.families.${key}
      outs:
        - data/features/${key}.parquet
        - data/features/${key}.issues.json
        - ${reports}/runs/featurize@${key}.json

  # The baseline: a forest on the 10 initial-state values of data/steps.parquet (its results
  # are named `initial`, which is why no feature family may be called so).
  baseline:
    cmd: python stages/train.py --family initial --n-jobs 2
    deps:
      - data/steps.parquet
      - stages/train.py
      - src/step_viability/__init__.py
      - src/step_viability/command_line.py
      - src/step_viability/compute/params.py
      - src/step_viability/config.py
      - src/step_viability/modeling/sklearn_threads.py
      - src/step_viability/dataset/params.py
      - src/step_viability/dataset/schema.py
      - src/step_viability/features/params.py
      - src/step_viability/features/windows.py
      - src/step_viability/modeling/bootstrap.py
      - src/step_viability/modeling/cross_validation.py
      - src/step_viability/modeling/design.py
      - src/step_viability/modeling/estimators.py
      - src/step_viability/modeling/groups.py
      - src/step_viability/modeling/metrics.py
      - src/step_viability/modeling/params.py
      - src/step_viability/paths.py
      - src/step_viability/persistence.py
      - src/step_viability/psv/channels.py
      - src/step_viability/psv/params.py
      - src/step_viability/report/figures.py
      - src/step_viability/section.py
      - src/step_viability/serving/params.py
      - src/step_viability/tracking
      - src/step_viability/workspace.py
    params:
      - dataset.grid.angle_step   # the lattice of cv.groups
      - dataset.grid.speed_step
      - model
      - cv
      - metrics
    outs:
      - ${reports}/oof/initial.csv
      - models/initial.skops
      - ${reports}/runs/train@initial.json
    metrics:
      - ${reports}/metrics/initial.json:
          cache: false
    plots:
      - ${reports}/plots/roc_initial.csv:
          cache: false
          x: fpr
          y: tpr

  # The per-family modeling stages: one branch per key of params.yaml features.families
  # (train@statistical, importance@statistical, ...). A family's branches depend on its own
  # feature table only, so adding or editing a family reruns that family's branches.
  train:
    foreach: ${features.families}
    do:
      cmd: python stages/train.py --family ${key} --n-jobs 2
      deps:
        - data/features/${key}.parquet
        - data/steps.parquet   # S1 of every row: the groups of cv.groups
        - stages/train.py
        - src/step_viability/__init__.py
        - src/step_viability/command_line.py
        - src/step_viability/compute/params.py
        - src/step_viability/config.py
        - src/step_viability/modeling/sklearn_threads.py
        - src/step_viability/dataset/params.py
        - src/step_viability/dataset/schema.py
        - src/step_viability/features/params.py
        - src/step_viability/features/windows.py
        - src/step_viability/modeling/bootstrap.py
        - src/step_viability/modeling/cross_validation.py
        - src/step_viability/modeling/design.py
        - src/step_viability/modeling/estimators.py
        - src/step_viability/modeling/groups.py
        - src/step_viability/modeling/metrics.py
        - src/step_viability/modeling/params.py
        - src/step_viability/paths.py
        - src/step_viability/persistence.py
        - src/step_viability/psv/channels.py
        - src/step_viability/psv/params.py
        - src/step_viability/report/figures.py
        - src/step_viability/section.py
        - src/step_viability/serving/params.py
        - src/step_viability/tracking
        - src/step_viability/workspace.py
      params:
        - dataset.grid.angle_step   # the lattice of cv.groups
        - dataset.grid.speed_step
        - model
        - cv
        - metrics
      outs:
        - ${reports}/oof/${key}.csv
        - models/${key}.skops
        - ${reports}/runs/train@${key}.json
      metrics:
        - ${reports}/metrics/${key}.json:
            cache: false
      plots:
        - ${reports}/plots/roc_${key}.csv:
            cache: false
            x: fpr
            y: tpr

  importance:
    foreach: ${features.families}
    do:
      cmd: python stages/importance.py --family ${key} --n-jobs 2
      deps:
        - data/features/${key}.parquet
        - data/steps.parquet   # S1 of every row: the groups of cv.groups
        - stages/importance.py
        - src/step_viability/__init__.py
        - src/step_viability/command_line.py
        - src/step_viability/compute/params.py
        - src/step_viability/config.py
        - src/step_viability/modeling/sklearn_threads.py
        - src/step_viability/dataset/params.py
        - src/step_viability/dataset/schema.py
        - src/step_viability/features/params.py
        - src/step_viability/features/windows.py
        - src/step_viability/modeling/bootstrap.py
        - src/step_viability/modeling/cross_validation.py
        - src/step_viability/modeling/design.py
        - src/step_viability/modeling/estimators.py
        - src/step_viability/modeling/groups.py
        - src/step_viability/modeling/importance.py
        - src/step_viability/modeling/metrics.py
        - src/step_viability/modeling/params.py
        - src/step_viability/paths.py
        - src/step_viability/psv/channels.py
        - src/step_viability/psv/params.py
        - src/step_viability/report/figures.py
        - src/step_viability/section.py
        - src/step_viability/serving/params.py
        - src/step_viability/tracking
        - src/step_viability/workspace.py
      params:
        - dataset.grid.angle_step   # the lattice of cv.groups
        - dataset.grid.speed_step
        - model
        - cv
        - metrics
        - importance
      outs:
        - ${reports}/importance/${key}:
            cache: false
        - ${reports}/runs/importance@${key}.json

  ablate:
    foreach: ${features.families}
    do:
      cmd: python stages/ablate.py --family ${key} --n-jobs 2
      deps:
        - data/features/${key}.parquet
        - data/steps.parquet   # S1 of every row: the groups of cv.groups
        - stages/ablate.py
        - src/step_viability/__init__.py
        - src/step_viability/command_line.py
        - src/step_viability/compute/params.py
        - src/step_viability/config.py
        - src/step_viability/modeling/sklearn_threads.py
        - src/step_viability/dataset/params.py
        - src/step_viability/dataset/schema.py
        - src/step_viability/features/params.py
        - src/step_viability/features/windows.py
        - src/step_viability/modeling/ablation.py
        - src/step_viability/modeling/bootstrap.py
        - src/step_viability/modeling/cross_validation.py
        - src/step_viability/modeling/design.py
        - src/step_viability/modeling/estimators.py
        - src/step_viability/modeling/groups.py
        - src/step_viability/modeling/importance.py
        - src/step_viability/modeling/metrics.py
        - src/step_viability/modeling/params.py
        - src/step_viability/paths.py
        - src/step_viability/psv/channels.py
        - src/step_viability/psv/params.py
        - src/step_viability/section.py
        - src/step_viability/serving/params.py
        - src/step_viability/tracking
        - src/step_viability/workspace.py
      params:
        - dataset.grid.angle_step   # the lattice of cv.groups
        - dataset.grid.speed_step
        - model
        - cv
        - metrics
        - importance
        - ablation
      outs:
        - ${reports}/ablation/${key}/details.json:
            cache: false
        - ${reports}/ablation/${key}/oof.csv:
            cache: false
        - ${reports}/ablation/${key}/roc.csv:
            cache: false
        - ${reports}/runs/ablate@${key}.json
      metrics:
        - ${reports}/ablation/${key}/metrics.json:
            cache: false

  tune:
    foreach: ${features.families}
    do:
      cmd: python stages/tune.py --family ${key} --n-jobs 2
      deps:
        - data/features/${key}.parquet
        - data/steps.parquet   # S1 of every row: the groups of cv.groups
        - stages/tune.py
        - src/step_viability/__init__.py
        - src/step_viability/command_line.py
        - src/step_viability/compute/params.py
        - src/step_viability/config.py
        - src/step_viability/modeling/sklearn_threads.py
        - src/step_viability/dataset/params.py
        - src/step_viability/dataset/schema.py
        - src/step_viability/features/params.py
        - src/step_viability/features/windows.py
        - src/step_viability/modeling/bootstrap.py
        - src/step_viability/modeling/cross_validation.py
        - src/step_viability/modeling/design.py
        - src/step_viability/modeling/estimators.py
        - src/step_viability/modeling/groups.py
        - src/step_viability/modeling/metrics.py
        - src/step_viability/modeling/params.py
        - src/step_viability/modeling/tuning.py
        - src/step_viability/paths.py
        - src/step_viability/psv/channels.py
        - src/step_viability/psv/params.py
        - src/step_viability/section.py
        - src/step_viability/serving/params.py
        - src/step_viability/tracking
        - src/step_viability/workspace.py
      params:
        - dataset.grid.angle_step   # the lattice of cv.groups
        - dataset.grid.speed_step
        # all of model: the default forest it is compared with, and the keys it does not search
        - model
        - cv
        - metrics
        - tuning
        - profiles.${profile}     # its tuning_trials (a key quick and paper leave out)
      outs:
        - ${reports}/tuning/${key}.json:
            cache: false
        - ${reports}/runs/tune@${key}.json

  report:
    cmd: python stages/report.py
    deps:
      - stages/report.py
      - src/step_viability/__init__.py
      - src/step_viability/command_line.py
      - src/step_viability/compute/executor.py
      - src/step_viability/compute/faults.py
      - src/step_viability/compute/params.py
      - src/step_viability/compute/shards.py
      - src/step_viability/config.py
      - src/step_viability/modeling/bootstrap.py
      - src/step_viability/modeling/sklearn_threads.py
      - src/step_viability/modeling/tuning.py
      - src/step_viability/dataset/fingerprint.py
      - src/step_viability/dataset/filters.py
      - src/step_viability/dataset/grid.py
      - src/step_viability/dataset/label_run.py
      - src/step_viability/dataset/labelling.py
      - src/step_viability/dataset/params.py
      - src/step_viability/dataset/pool.py
      - src/step_viability/dataset/sampling.py
      - src/step_viability/dataset/schema.py
      - src/step_viability/dataset/selection.py
      - src/step_viability/dataset/steps.py
      - src/step_viability/digest.py
      - src/step_viability/features/_common.py
      - src/step_viability/features/advanced.py
      - src/step_viability/features/extract.py
      - src/step_viability/features/params.py
      - src/step_viability/features/registry.py
      - src/step_viability/features/statistical.py
      - src/step_viability/features/temporal.py
      - src/step_viability/features/windows.py
      - src/step_viability/modeling/ablation.py
      - src/step_viability/modeling/cross_validation.py
      - src/step_viability/modeling/estimators.py
      - src/step_viability/modeling/importance.py
      - src/step_viability/modeling/metrics.py
      - src/step_viability/modeling/params.py
      - src/step_viability/modeling/results.py
      - src/step_viability/paths.py
      - src/step_viability/persistence.py
      - src/step_viability/psv
      - src/step_viability/report/analysis.py
      - src/step_viability/report/document.py
      - src/step_viability/report/figures.py
      - src/step_viability/report/findings.py
      - src/step_viability/report/inputs.py
      - src/step_viability/report/leakage.py
      - src/step_viability/report/markdown.py
      - src/step_viability/report/offgrid.py
      - src/step_viability/report/paper.py
      - src/step_viability/report/stick.py
      - src/step_viability/robot
      - src/step_viability/section.py
      - src/step_viability/serving/artifact.py
      - src/step_viability/serving/classifier.py
      - src/step_viability/serving/domain.py
      - src/step_viability/serving/falls.py
      - src/step_viability/serving/forest.py
      - src/step_viability/serving/params.py
      - src/step_viability/serving/registry.py
      - src/step_viability/stats.py
      - src/step_viability/tracking
      - src/step_viability/workspace.py
      - ${reports}/metrics
      - ${reports}/oof
      - ${reports}/plots
      - ${reports}/importance
      - ${reports}/ablation
      - ${reports}/tuning
      - ${reports}/dataset
      - ${reports}/holdout                       # holdout_score and cv_groups
      - reports/benchmarks/label_audit.json   # committed by benchmarks/label_audit.py
      - ${reports}/baseline                      # committed snapshot of an earlier run
      - ${reports}/serving/champion.json
      - data/steps.parquet
      - data/psv_library.parquet                # the labeller's fingerprint
    params:
      - profile
      - features.families
      - psv                                     # trunk_range, min_com_height, the labeller
      - dataset.grid
      - champion.model_name
      - champion.alias
    outs:
      - ${reports}/report.md:
          cache: false
      - ${reports}/figures:
          cache: false
      - ${reports}/findings.json:
          cache: false
      - ${reports}/runs/report.json

  # The champion (docs/serving.md): selection by champion.rule, refit, latency profile,
  # MLflow registry. latency.json is measured, hence not cached, which also turns DVC's run
  # cache off for this stage: a restored stage would skip the registration.
  register:
    cmd: python stages/register.py --n-jobs 2
    deps:
      - stages/register.py
      - src/step_viability/__init__.py
      - src/step_viability/command_line.py
      - src/step_viability/compute/params.py
      - src/step_viability/config.py
      - src/step_viability/modeling/sklearn_threads.py
      - src/step_viability/dataset/params.py
      - src/step_viability/dataset/schema.py
      - src/step_viability/digest.py
      - src/step_viability/features/_common.py
      - src/step_viability/features/advanced.py
      - src/step_viability/features/extract.py
      - src/step_viability/features/params.py
      - src/step_viability/features/registry.py
      - src/step_viability/features/statistical.py
      - src/step_viability/features/temporal.py
      - src/step_viability/features/windows.py
      - src/step_viability/modeling/cross_validation.py
      - src/step_viability/modeling/design.py
      - src/step_viability/modeling/estimators.py
      - src/step_viability/modeling/importance.py
      - src/step_viability/modeling/metrics.py
      - src/step_viability/modeling/params.py
      - src/step_viability/modeling/results.py
      - src/step_viability/paths.py
      - src/step_viability/persistence.py
      - src/step_viability/psv/channels.py
      - src/step_viability/psv/params.py
      - src/step_viability/report/figures.py
      - src/step_viability/robot/parameters.py
      - src/step_viability/section.py
      - src/step_viability/serving/artifact.py
      - src/step_viability/serving/champion.py
      - src/step_viability/serving/classifier.py
      - src/step_viability/serving/domain.py
      - src/step_viability/serving/falls.py
      - src/step_viability/serving/forest.py
      - src/step_viability/serving/latency.py
      - src/step_viability/serving/params.py
      - src/step_viability/serving/registry.py
      - src/step_viability/serving/selection.py
      - src/step_viability/tracking
      - src/step_viability/workspace.py
      - data/steps.parquet    # also the certified plans: the fall rule's tolerances
      - data/features
      - ${reports}/oof
      - ${reports}/ablation
      - ${reports}/importance
    params:
      - features
      - model
      - cv
      - importance
      - ablation
      - champion
      - psv.trunk_range       # the fall rule's bounds
      - psv.min_com_height
    outs:
      - models/champion
      - ${reports}/serving/example_request.json
      - ${reports}/serving/latency.json:
          cache: false
      - ${reports}/serving/registry.json:
          cache: false
      - ${reports}/serving/champion.png:
          cache: false
      - ${reports}/runs/register.json
    metrics:
      - ${reports}/serving/champion.json:
          cache: false

  # The champion as C (docs/serving.md), compiled and checked against Python on every
  # balanced step; the check's timing is measured, hence not cached.
  export:
    cmd: python stages/export.py
    deps:
      - stages/export.py
      - src/step_viability/__init__.py
      - src/step_viability/command_line.py
      - src/step_viability/compute/params.py
      - src/step_viability/config.py
      - src/step_viability/modeling/sklearn_threads.py
      - src/step_viability/dataset/params.py
      - src/step_viability/dataset/schema.py
      - src/step_viability/digest.py
      - src/step_viability/features/_common.py
      - src/step_viability/features/advanced.py
      - src/step_viability/features/extract.py
      - src/step_viability/features/params.py
      - src/step_viability/features/registry.py
      - src/step_viability/features/statistical.py
      - src/step_viability/features/temporal.py
      - src/step_viability/features/windows.py
      - src/step_viability/modeling/cross_validation.py
      - src/step_viability/modeling/design.py
      - src/step_viability/modeling/estimators.py
      - src/step_viability/modeling/importance.py
      - src/step_viability/modeling/metrics.py
      - src/step_viability/modeling/params.py
      - src/step_viability/modeling/results.py
      - src/step_viability/paths.py
      - src/step_viability/persistence.py
      - src/step_viability/psv/channels.py
      - src/step_viability/psv/params.py
      - src/step_viability/robot/parameters.py
      - src/step_viability/section.py
      - src/step_viability/serving/artifact.py
      - src/step_viability/serving/c_export
      - src/step_viability/serving/champion.py
      - src/step_viability/serving/classifier.py
      - src/step_viability/serving/domain.py
      - src/step_viability/serving/falls.py
      - src/step_viability/serving/forest.py
      - src/step_viability/serving/latency.py
      - src/step_viability/serving/params.py
      - src/step_viability/serving/selection.py
      - src/step_viability/tracking
      - src/step_viability/workspace.py
      - models/champion
      - data/steps.parquet
    params:
      - features.series
    outs:
      - models/embedded
      - ${reports}/runs/export.json
      - ${reports}/serving/embedded.json:
          cache: false

  # The held-out set (docs/holdout.md): continuous states between the grid points, drawn
  # uniformly inside the grid's hull through the pool's filters, labelled by the label
  # stage's executor (shards: resumable) until the profile's n_holdout have a label.
  holdout:
    cmd: python stages/holdout.py
    deps:
      - stages/holdout.py
      - src/step_viability/__init__.py
      - src/step_viability/command_line.py
      - src/step_viability/compute/executor.py
      - src/step_viability/compute/faults.py
      - src/step_viability/compute/params.py
      - src/step_viability/compute/shards.py
      - src/step_viability/config.py
      - src/step_viability/dataset/filters.py
      - src/step_viability/dataset/grid.py
      - src/step_viability/dataset/holdout.py
      - src/step_viability/dataset/label_run.py
      - src/step_viability/dataset/labelling.py
      - src/step_viability/dataset/params.py
      - src/step_viability/dataset/pool.py
      - src/step_viability/dataset/sampling.py
      - src/step_viability/dataset/schema.py
      - src/step_viability/dataset/selection.py
      - src/step_viability/digest.py
      - src/step_viability/features/params.py
      - src/step_viability/features/windows.py
      - src/step_viability/modeling/params.py
      - src/step_viability/paths.py
      - src/step_viability/psv
      - src/step_viability/robot
      - src/step_viability/section.py
      - src/step_viability/serving/params.py
      - src/step_viability/stats.py
      - src/step_viability/tracking
      - src/step_viability/workspace.py
      - data/conditions.parquet
      - data/psv_library.parquet
    params:
      - psv
      - profile
      - profiles.${profile}
      - dataset.grid
      - dataset.filters
      - dataset.seed
    outs:
      - data/holdout/shards:
          persist: true
          cache: false
      - data/holdout/sampler.json:
          persist: true
          cache: false
      - data/holdout/timing.parquet:   # wall times: not deterministic, so not cached
          cache: false
      - data/holdout.parquet
      - ${reports}/runs/holdout.json
    metrics:
      - ${reports}/dataset/holdout.json:
          cache: false

  # Every classifier on the held-out states beside its out-of-fold figure (docs/holdout.md):
  # the families, the baseline, the champion family's top-k and PCA-k arms refit on the whole
  # balanced set, the served champion; bootstrap intervals, visible falls apart, refusals.
  holdout_score:
    cmd: python stages/holdout_score.py --n-jobs 2
    deps:
      # the script's import closure (tests/test_dvc_deps.py); dataset.holdout, for the check
      # of the states, brings the PSV
      - stages/holdout_score.py
      - src/step_viability/__init__.py
      - src/step_viability/command_line.py
      - src/step_viability/compute/executor.py
      - src/step_viability/compute/faults.py
      - src/step_viability/compute/params.py
      - src/step_viability/compute/shards.py
      - src/step_viability/config.py
      - src/step_viability/modeling/sklearn_threads.py
      - src/step_viability/dataset/filters.py
      - src/step_viability/dataset/grid.py
      - src/step_viability/dataset/holdout.py
      - src/step_viability/dataset/label_run.py
      - src/step_viability/dataset/labelling.py
      - src/step_viability/dataset/params.py
      - src/step_viability/dataset/pool.py
      - src/step_viability/dataset/sampling.py
      - src/step_viability/dataset/schema.py
      - src/step_viability/dataset/selection.py
      - src/step_viability/digest.py
      - src/step_viability/features/_common.py
      - src/step_viability/features/advanced.py
      - src/step_viability/features/extract.py
      - src/step_viability/features/params.py
      - src/step_viability/features/registry.py
      - src/step_viability/features/statistical.py
      - src/step_viability/features/temporal.py
      - src/step_viability/features/windows.py
      - src/step_viability/modeling/bootstrap.py
      - src/step_viability/modeling/cross_validation.py
      - src/step_viability/modeling/design.py
      - src/step_viability/modeling/estimators.py
      - src/step_viability/modeling/importance.py
      - src/step_viability/modeling/metrics.py
      - src/step_viability/modeling/offgrid.py
      - src/step_viability/modeling/params.py
      - src/step_viability/modeling/results.py
      - src/step_viability/paths.py
      - src/step_viability/persistence.py
      - src/step_viability/psv
      - src/step_viability/robot
      - src/step_viability/section.py
      - src/step_viability/serving/artifact.py
      - src/step_viability/serving/champion.py
      - src/step_viability/serving/classifier.py
      - src/step_viability/serving/domain.py
      - src/step_viability/serving/falls.py
      - src/step_viability/serving/forest.py
      - src/step_viability/serving/latency.py
      - src/step_viability/serving/offgrid.py
      - src/step_viability/serving/params.py
      - src/step_viability/serving/selection.py
      - src/step_viability/stats.py
      - src/step_viability/tracking
      - src/step_viability/workspace.py
      - data/holdout.parquet
      - data/labels.parquet
      - data/steps.parquet
      - data/psv_library.parquet
      - data/features
      - models/champion
      # written with models/<name>.skops by train@<family> and baseline: every family of
      # features.families and the baseline, without naming them here
      - ${reports}/oof
      - ${reports}/ablation
      - ${reports}/importance
    params:
      - profile
      - features
      - model         # the top-k and PCA-k arms refit here
      - ablation
      - holdout
    outs:
      - ${reports}/holdout/scores.json:
          cache: false
      - ${reports}/runs/holdout_score.json
    metrics:
      - ${reports}/holdout/metrics.json:
          cache: false

  # The champion's family under random and grouped CV (cv.groups none, posture, block) with
  # the share of test states that have a grid neighbour in their training folds.
  cv_groups:
    cmd: python stages/cv_groups.py --n-jobs 2
    deps:
      # the script's import closure (tests/test_dvc_deps.py)
      - stages/cv_groups.py
      - src/step_viability/__init__.py
      - src/step_viability/command_line.py
      - src/step_viability/compute/params.py
      - src/step_viability/config.py
      - src/step_viability/modeling/sklearn_threads.py
      - src/step_viability/dataset/params.py
      - src/step_viability/dataset/schema.py
      - src/step_viability/digest.py
      - src/step_viability/features/_common.py
      - src/step_viability/features/advanced.py
      - src/step_viability/features/extract.py
      - src/step_viability/features/params.py
      - src/step_viability/features/registry.py
      - src/step_viability/features/statistical.py
      - src/step_viability/features/temporal.py
      - src/step_viability/features/windows.py
      - src/step_viability/modeling/bootstrap.py
      - src/step_viability/modeling/cross_validation.py
      - src/step_viability/modeling/design.py
      - src/step_viability/modeling/estimators.py
      - src/step_viability/modeling/groups.py
      - src/step_viability/modeling/metrics.py
      - src/step_viability/modeling/params.py
      - src/step_viability/paths.py
      - src/step_viability/persistence.py
      - src/step_viability/psv/channels.py
      - src/step_viability/psv/params.py
      - src/step_viability/robot/parameters.py
      - src/step_viability/section.py
      - src/step_viability/serving/artifact.py
      - src/step_viability/serving/classifier.py
      - src/step_viability/serving/domain.py
      - src/step_viability/serving/falls.py
      - src/step_viability/serving/forest.py
      - src/step_viability/serving/params.py
      - src/step_viability/tracking
      - src/step_viability/workspace.py
      - data/steps.parquet
      - data/features
      - models/champion
    params:
      - dataset.grid.angle_step   # the lattice of the groups and of the neighbours
      - dataset.grid.speed_step
      - model
      - cv
      - metrics
      - holdout
    outs:
      - ${reports}/runs/cv_groups.json
    metrics:
      - ${reports}/holdout/cv_groups.json:
          cache: false
