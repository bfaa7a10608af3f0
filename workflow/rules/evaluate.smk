rule evaluate:
    """The volume as it will be made against the target: renders under the paper's lights, errors, profiles (Sec. 6)."""
    input:
        unpack(stage_rule_inputs("evaluate")),
    output:
        **stage_rule_outputs("evaluate"),
    params:
        **stage_rule_params("evaluate"),
        benchmarks=upstream_benchmarks("evaluate"),
    log:
        stage_log("evaluate"),
    benchmark:
        stage_benchmark("evaluate")
    threads: 2
    resources:
        mem_mb=4000,
        runtime=30,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/evaluate.py"

