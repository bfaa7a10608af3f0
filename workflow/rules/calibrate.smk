rule calibrate:
    """Fit sigma_a and sigma_s' of each measured basis material (Jensen et al. 2001); pass given ones through."""
    input:
        measurements=stage_files("calibrate"),
    output:
        materials="results/calibrate/{key}/materials.json",
        plot=report(
            "results/calibrate/{key}/calibration.png",
            caption="../report/calibration.rst",
            category="Calibration",
        ),
    params:
        materials=stage_params("calibrate", "materials"),
        calibration=stage_params("calibrate", "calibration"),
        eta=stage_params("calibrate", "eta"),
    log:
        "logs/calibrate/{key}.log",
    benchmark:
        "benchmarks/calibrate/{key}.tsv"
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        "../../envs/sssfab.yaml"
    script:
        "../scripts/calibrate.py"
