# The QC report of every run (docs/cli.md): <output_dir>/report/index.html with PNG figures.
# The figures also enter `snakemake --configfile FLIGHT.yaml --report report.html`.


rule write_report:
    input:
        baseline=OUT / "baseline.h5",
        trajectories=OUT / "trajectories.h5",
        ant1=WORK / "ant1" / "frames.h5",
        ant2=WORK / "ant2" / "frames.h5",
    output:
        report=report(
            directory(OUT / "report"),
            patterns=["{name}.png"],
            caption="../report/figure.rst",
            category="Quality control",
        ),
    params:
        run_json=RUN_JSON,
        uses=uses("write_report"),
        code=code_of("write_report"),
    log:
        OUT / "logs" / "write_report.log",
    benchmark:
        OUT / "benchmarks" / "write_report.tsv"
    script:
        "../scripts/write_report.py"
