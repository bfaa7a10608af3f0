rule homogeneous:
    """Map the homogeneous target to the nearest layout of the gamut (paper Sec. 4.1, Eq. 3)."""
    input:
        gamut=upstream_output("homogeneous", "gamut", "gamut"),
        target_files=stage_files("homogeneous"),
    output:
        volume="results/homogeneous/{key}/volume.npz",
        metrics="results/homogeneous/{key}/metrics.json",
        plot=report(
            "results/homogeneous/{key}/profiles.png",
            caption="../report/homogeneous.rst",
            category="Homogeneous mapping",
        ),
    params:
        target=stage_params("homogeneous", "target"),
        mapping=stage_params("homogeneous", "mapping"),
    log:
        "logs/homogeneous/{key}.log",
    benchmark:
        "benchmarks/homogeneous/{key}.tsv"
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/homogeneous.py"
