name: ctbundle
display_name: ctbundle
contributions:
  commands:
    - id: ctbundle.read_results
      python_name: ctbundle.napari._widget:get_results_reader
      title: Open a ctbundle results folder
    - id: ctbundle.read_volume
      python_name: ctbundle.napari._widget:get_volume_reader
      title: Open a CT volume to scale (ctbundle)
    - id: ctbundle.track_widget
      python_name: ctbundle.napari._widget:TrackWidget
      title: Track filaments (ctbundle)
  readers:
    - command: ctbundle.read_results
      accepts_directories: true
      filename_patterns: ["*"]
    - command: ctbundle.read_volume
      accepts_directories: true
      filename_patterns: ["*.tif", "*.tiff", "*.npy", "*.zarr"]
  widgets:
    - command: ctbundle.track_widget
      display_name: Track filaments
