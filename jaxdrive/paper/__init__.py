"""The paper's experiments, one module each with its ``demo_step(out_dir: Path, quick: bool) -> dict``: paths
(Figs. 10-12), tracking (Fig. 13), policies (Table III), scenarios (Fig. 14). jaxdrive.workflows.demo runs them
as demo steps and experiments/*.py are thin command-line callers."""
