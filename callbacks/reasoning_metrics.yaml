# Reasoning metrics (BLEU-4, CIDEr, METEOR, token accuracy per source) + the frozen-generalist check.
# Compose with a stage that does not list it already, e.g.
#   motvla validate --config my_stage.yaml --config callbacks/reasoning_metrics.yaml
trainer:
  callbacks+:
    - class_path: motvla.train.callbacks.reasoning_metrics.ReasoningMetrics
      init_args:
        meteor: true
        table_rows: 32
        check_generalist: true
