rule factorize:
    """The target's per-pixel scattering profiles P_x(r): its SubEdit factorisation (paper Sec. 4.2)."""
    input:
        unpack(stage_rule_inputs("factorize")),
    output:
        **stage_rule_outputs("factorize"),
    params:
        **stage_rule_params("factorize"),
    log:
        stage_log("factorize"),
    benchmark:
        stage_benchmark("factorize")
    threads: 1
    resources:
        mem_mb=4000,
        runtime=20,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/factorize.py"
