# Sourced by the scripts: the environment every sphpoisson command runs in.
# Debian's petsc4py.pth finds petsc4py through PETSC_DIR unless petsc-dev registered its alternative.
export PETSC_DIR=${PETSC_DIR:-/usr/lib/petscdir/petsc3.18/x86_64-linux-gnu-real}
# Open MPI as root, oversubscription on small machines, TCP transport (containers), kill a hung job.
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
export OMPI_MCA_rmaps_base_oversubscribe=true PRTE_MCA_rmaps_default_mapping_policy=:oversubscribe
export OMPI_MCA_btl=${OMPI_MCA_btl:-tcp,self} OMPI_MCA_pml=${OMPI_MCA_pml:-ob1}
export OMPI_MCA_plm_ssh_agent=false OMPI_MCA_mpi_yield_when_idle=true
export OMPI_MCA_btl_base_warn_component_unused=false
export MPIEXEC_TIMEOUT=${MPIEXEC_TIMEOUT:-900}
export PATH="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)/.venv/bin:$PATH"
