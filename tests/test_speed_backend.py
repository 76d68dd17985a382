"""EGL device selection (GPU readiness), checked on described devices: no GPU needed."""

from covpr_sim.render.backend import EGLDeviceInfo, select_egl_device

SOFTWARE = EGLDeviceInfo(2, ("EGL_MESA_device_software", "EGL_EXT_device_drm_render_node"))
GPU1 = EGLDeviceInfo(0, ("EGL_NV_device_cuda", "EGL_EXT_device_drm"), cuda_device=1, drm_file="/dev/dri/card1")
GPU0 = EGLDeviceInfo(1, ("EGL_NV_device_cuda", "EGL_EXT_device_drm"), cuda_device=0, drm_file="/dev/dri/card0")
OTHER = EGLDeviceInfo(3, ("EGL_EXT_device_drm",), drm_file="/dev/dri/card2")


def test_cpu_machine_uses_the_software_device():
    assert select_egl_device([SOFTWARE], {}) == SOFTWARE
    assert "llvmpipe" in SOFTWARE.describe()
    assert select_egl_device([], {}) is None


def test_nvidia_device_of_the_wanted_cuda_ordinal_wins():
    devices = [GPU1, GPU0, SOFTWARE]
    assert select_egl_device(devices, {}) == GPU0  # CUDA device 0 by default, whatever the EGL order
    assert select_egl_device(devices, {"COVPR_CUDA_DEVICE": "1"}) == GPU1
    assert select_egl_device(devices, {"COVPR_CUDA_DEVICE": "7"}) == GPU1  # no such ordinal: first NVIDIA
    assert "NVIDIA GPU (CUDA device 0)" in GPU0.describe()


def test_hardware_before_software_and_explicit_choice_respected():
    assert select_egl_device([SOFTWARE, OTHER], {}) == OTHER
    assert select_egl_device([GPU1, GPU0, SOFTWARE], {"EGL_DEVICE_ID": "2"}) == SOFTWARE
    assert select_egl_device([SOFTWARE], {"EGL_DEVICE_ID": "5"}) is None  # pyrender then reports the bad id
