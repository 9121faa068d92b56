"""What a results folder shows: paper-style figures, pyvista/trimesh renderings and report.html."""

from ._browser import BROWSERS, find_browser, CHECK, open_page
from ._figures import (
    plot_model,
    plot_simulation,
    plot_radii,
    plot_bundle_radii,
    plot_phi_r,
    plot_phi_predicted,
    plot_alpha,
    plot_migration,
    plot_contacts,
    plot_axis_view,
    plot_model_fit,
    plot_worst_slice,
    plot_all,
    axis_frame,
)
from ._html import SavedResults, load_results, render_results, write_report
from ._render import (
    centrelines,
    tube_mesh,
    filament_meshes,
    surface_mesh,
    export_mesh,
    render_tubes,
    render_slab,
    turntable,
    show_tubes,
    MESH_FORMATS,
    require_ffmpeg,
    require_display,
)

__all__ = ["BROWSERS", "find_browser", "CHECK", "open_page", "plot_model", "plot_simulation", "plot_radii",
           "plot_bundle_radii",
           "plot_phi_r", "plot_phi_predicted", "plot_alpha", "plot_migration", "plot_contacts", "plot_axis_view",
           "plot_model_fit", "plot_worst_slice", "plot_all", "SavedResults", "load_results", "render_results",
           "write_report", "centrelines", "tube_mesh", "filament_meshes", "surface_mesh", "export_mesh",
           "render_tubes", "render_slab", "turntable", "show_tubes", "MESH_FORMATS", "axis_frame", "require_ffmpeg",
           "require_display"]
