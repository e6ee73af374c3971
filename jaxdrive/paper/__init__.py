"""The paper's experiments as installed functions ``run(out_dir, quick) -> dict`` (Figs. 10-12 paths,
Fig. 13 tracking, Table III policies, Fig. 14 scenarios); jaxdrive.workflows.demo runs them as demo steps and
experiments/*.py are thin command-line callers."""
