# SegComp ABW range images with GT labels (Hoover et al. 1996) -> env3d_torch.data.readers.read_abw(**keys except name).
name: abw                   # dataset selector (not a reader argument)
path: ${oc.env:ENV3D_DATA,../shared/data}/abw  # folder with abw.test.N.range / .gt-seg (or one .range file)
indices: null               # list of image numbers; null = every image in the folder (0-14 here)
