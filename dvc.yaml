stages:
  # One branch per family of params.yaml features.families (featurize@statistical, ...): editing
  # a family changes only its own params key, so only its branch reruns.
  featurize:
    foreach: ${features.families}
    do:
      cmd: python stages/featurize.py --family ${key}
      deps:
        - data/steps.parquet
        - src/step_viability/features
        - stages/featurize.py
      params:
        - features.series
        - features.families.${key}
      outs:
        - data/features/${key}.parquet
        - data/features/${key}.issues.json
