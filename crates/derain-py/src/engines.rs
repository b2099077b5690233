//! `Derainer`, `Steerer` and `Pipeline` as Python classes over the core's types.
//!
//! Each class is frozen (immutable once loaded) and wraps a core value that is `Send + Sync`
//! with one shared plan, so any number of Python threads may call the same object at once:
//! every call copies its frame while attached, then runs tract detached from the interpreter.

use std::path::PathBuf;
use std::sync::{Mutex, PoisonError};
use std::time::Duration;

use derain_core::{
    image::{DynamicImage, RgbImage},
    Derainer, FrameHistory, Limits, LoadOptions, ModelInfo, Pipeline, PipelineOutput, Steerer,
    VectorWidth,
};
use numpy::{PyArray3, PyArrayDyn};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays::{image_from_array, rgb_to_array, tensor_from_array, tensor_to_array};
use crate::errors::{invalid_input, to_py_err};

/// A keyword argument that must be a whole number of `0..=u64::MAX`, read so that anything else
/// (a negative or huge int, a float, a string) is the `InputError` the stubs promise rather than
/// pyo3's `OverflowError` or `TypeError`.
fn whole_number(value: Option<&Bound<'_, PyAny>>, name: &str) -> PyResult<Option<u64>> {
    value
        .map(|value| {
            value.extract::<u64>().map_err(|_| {
                let shown = value
                    .repr()
                    .map_or_else(|_| "?".to_owned(), |r| r.to_string());
                invalid_input(format!(
                    "{name} must be a positive whole number, not {shown}"
                ))
            })
        })
        .transpose()
}

/// The engine's limits for a `max_pixels` keyword (the core's default without one).
pub(crate) fn limits(max_pixels: Option<&Bound<'_, PyAny>>) -> PyResult<Limits> {
    match whole_number(max_pixels, "max_pixels")? {
        Some(0) => Err(invalid_input("max_pixels must be positive".to_owned())),
        Some(max_pixels) => Ok(Limits {
            max_pixels,
            ..Limits::default()
        }),
        None => Ok(Limits::default()),
    }
}

/// Which vectors the direct ops' loops use on this CPU by default: "AVX-512 (16 lanes)",
/// "AVX2 + FMA (8 lanes)" or "none (tract's lowering)".
#[pyfunction]
pub(crate) fn direct_vectors() -> String {
    VectorWidth::host().to_string()
}

/// Which of tract's matrix kernels this process runs (the core's policy, applied once per process
/// as a model load would): "tract's default kernels", "tract's 256-bit FMA kernels (its AVX-512
/// ones off)" or "tract's default kernels (AVX-512, kept on this full-width AVX-512 CPU)".
#[pyfunction]
pub(crate) fn tract_kernels() -> String {
    derain_core::apply_kernel_policy().to_string()
}

/// The load options for `vector_lanes`: the core's defaults, or the direct ops' loops laid out
/// for 8 (AVX2) or 16 (AVX-512) lanes per vector, so a benchmark can time both widths in one
/// process (`scripts/bench_core.py`).
fn load_options(vector_lanes: Option<&Bound<'_, PyAny>>) -> PyResult<LoadOptions> {
    match whole_number(vector_lanes, "vector_lanes")? {
        None => Ok(LoadOptions::default()),
        Some(lanes @ (8 | 16)) => Ok(LoadOptions {
            direct_lanes: lanes as usize,
            ..LoadOptions::default()
        }),
        Some(other) => Err(invalid_input(format!(
            "vector_lanes must be 8 or 16, not {other}"
        ))),
    }
}

/// An engine loaded off the GIL, with the pixel limit and load options its keyword arguments ask
/// for (`max_pixels`, `vector_lanes`); `Derainer` and `Steerer` differ only in `load`.
fn load_engine<T: Send>(
    py: Python<'_>,
    max_pixels: Option<&Bound<'_, PyAny>>,
    vector_lanes: Option<&Bound<'_, PyAny>>,
    load: impl FnOnce(Limits, &LoadOptions) -> derain_core::Result<T> + Send,
) -> PyResult<T> {
    let limits = limits(max_pixels)?;
    let options = load_options(vector_lanes)?;
    py.detach(|| load(limits, &options))
        .map_err(|err| to_py_err(py, err))
}

/// The core's `ModelInfo` (it is `Serialize`) as a plain dict, via Python's own JSON parser so
/// nested contract and provenance objects arrive as dicts and lists.
fn info_dict<'py>(py: Python<'py>, info: &ModelInfo) -> PyResult<Bound<'py, PyAny>> {
    let json = serde_json::to_string(info)
        .map_err(|err| invalid_input(format!("model info is not serialisable: {err}")))?;
    py.import("json")?.call_method1("loads", (json,))
}

fn seconds(duration: Duration) -> f64 {
    duration.as_secs_f64()
}

/// A window of frames from Python (a list or tuple of uint8 arrays, oldest first), each prepared
/// by the contract; its length must be the model's window.
fn prepared_window(
    py: Python<'_>,
    derainer: &Derainer,
    frames: &Bound<'_, PyAny>,
) -> PyResult<Vec<RgbImage>> {
    // One frame past the window is enough to refuse it: an endless iterator is never drained.
    let images = frames
        .try_iter()
        .map_err(|_| invalid_input("a window is a list of frames, oldest first".to_owned()))?
        .take(derainer.frames() + 1)
        .map(|frame| image_from_array(&frame?, derainer.limits()))
        .collect::<PyResult<Vec<_>>>()?;
    let frames = derainer.frames();
    if images.len() != frames {
        let got = if images.len() > frames {
            format!("more than {frames}")
        } else {
            images.len().to_string()
        };
        return Err(invalid_input(format!(
            "this model reads windows of {frames} consecutive frames, got {got}"
        )));
    }
    py.detach(|| {
        images
            .iter()
            .map(|image| derainer.prepare(image))
            .collect::<derain_core::Result<Vec<_>>>()
    })
    .map_err(|err| to_py_err(py, err))
}

/// A loaded deraining model (derain_net or PReNet) with its contract.
#[pyclass(frozen, module = "derain", name = "Derainer")]
pub(crate) struct PyDerainer {
    inner: Derainer,
}

impl PyDerainer {
    /// A numpy frame through one of the core's frame-in, image-out calls, detached from the
    /// interpreter, and the image back as numpy.
    fn frame_through<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
        derain: fn(&Derainer, &DynamicImage) -> derain_core::Result<RgbImage>,
    ) -> PyResult<Bound<'py, PyArray3<u8>>> {
        let image = image_from_array(frame, self.inner.limits())?;
        let derained = py
            .detach(|| derain(&self.inner, &image))
            .map_err(|err| to_py_err(py, err))?;
        Ok(rgb_to_array(py, derained))
    }
}

#[pymethods]
impl PyDerainer {
    #[new]
    #[pyo3(signature = (path, *, max_pixels = None, vector_lanes = None))]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        max_pixels: Option<Bound<'_, PyAny>>,
        vector_lanes: Option<Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let (max_pixels, vector_lanes) = (max_pixels.as_ref(), vector_lanes.as_ref());
        let inner = load_engine(py, max_pixels, vector_lanes, |limits, options| {
            Derainer::load_with(&path, limits, options)
        })?;
        Ok(PyDerainer { inner })
    }

    /// Any uint8 frame in, the derained (256, 256, 3) uint8 frame out.
    fn derain<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray3<u8>>> {
        self.frame_through(py, frame, Derainer::derain)
    }

    /// Any uint8 frame in, the derained frame at its own size out ((H, W, 3) uint8): every
    /// square of its short side through the network, the correction carried to the camera's
    /// pixels by a guided filter (`derain_core::full_frame`).
    fn derain_full<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray3<u8>>> {
        self.frame_through(py, frame, Derainer::derain_full)
    }

    /// Derains the last of a window of consecutive frames (a list, oldest first, as long as
    /// `frames`); each frame is prepared by the contract first.
    fn derain_window<'py>(
        &self,
        py: Python<'py>,
        frames: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray3<u8>>> {
        let window = prepared_window(py, &self.inner, frames)?;
        let derained = py
            .detach(|| self.inner.derain_window(&window.iter().collect::<Vec<_>>()))
            .map_err(|err| to_py_err(py, err))?;
        Ok(rgb_to_array(py, derained))
    }

    /// How many consecutive frames the model reads (1, or K for a temporal model).
    #[getter]
    fn frames(&self) -> usize {
        self.inner.frames()
    }

    /// The contract's crop and resize under this model's pixel limit.
    fn prepare<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray3<u8>>> {
        let image = image_from_array(frame, self.inner.limits())?;
        let prepared = py
            .detach(|| self.inner.prepare(&image))
            .map_err(|err| to_py_err(py, err))?;
        Ok(rgb_to_array(py, prepared))
    }

    /// The raw network: the contract's float32 input tensor in, its output tensor out.
    fn run_tensor<'py>(
        &self,
        py: Python<'py>,
        tensor: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        let contract = self.inner.contract();
        let input = tensor_from_array(tensor, &contract.input.shape)?;
        let output = py
            .detach(|| self.inner.run_tensor(&input))
            .map_err(|err| to_py_err(py, err))?;
        tensor_to_array(py, output, &contract.output.shape)
    }

    /// Name, path, kind, input/output names and shapes, contract and provenance.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        info_dict(py, self.inner.info())
    }

    #[getter]
    fn path(&self) -> PathBuf {
        self.inner.info().path.clone()
    }

    fn __repr__(&self) -> String {
        format!(
            "Derainer({:?})",
            self.inner.info().path.display().to_string()
        )
    }
}

/// A loaded steering model (PilotNet) with its contract.
#[pyclass(frozen, module = "derain", name = "Steerer")]
pub(crate) struct PySteerer {
    inner: Steerer,
}

#[pymethods]
impl PySteerer {
    #[new]
    #[pyo3(signature = (path, *, max_pixels = None, vector_lanes = None))]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        max_pixels: Option<Bound<'_, PyAny>>,
        vector_lanes: Option<Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let (max_pixels, vector_lanes) = (max_pixels.as_ref(), vector_lanes.as_ref());
        let inner = load_engine(py, max_pixels, vector_lanes, |limits, options| {
            Steerer::load_with(&path, limits, options)
        })?;
        Ok(PySteerer { inner })
    }

    /// The steering-wheel angle in degrees (positive = right) for any uint8 frame.
    fn steer(&self, py: Python<'_>, frame: &Bound<'_, PyAny>) -> PyResult<f32> {
        let image = image_from_array(frame, self.inner.limits())?;
        py.detach(|| self.inner.steer(&image))
            .map_err(|err| to_py_err(py, err))
    }

    /// The raw network: the (1, 3, 66, 200) YUV tensor in, the (1, 1) output out.
    fn run_tensor<'py>(
        &self,
        py: Python<'py>,
        tensor: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        let contract = self.inner.contract();
        let input = tensor_from_array(tensor, &contract.input.shape)?;
        let output = py
            .detach(|| self.inner.run_tensor(&input))
            .map_err(|err| to_py_err(py, err))?;
        tensor_to_array(py, output, &contract.output.shape)
    }

    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        info_dict(py, self.inner.info())
    }

    #[getter]
    fn path(&self) -> PathBuf {
        self.inner.info().path.clone()
    }

    fn __repr__(&self) -> String {
        format!(
            "Steerer({:?})",
            self.inner.info().path.display().to_string()
        )
    }
}

/// Derain, then steer on the derained and on the raw frame.
///
/// Besides single frames (`run`) and explicit windows (`run_window`), a pipeline keeps the
/// history of one stream for `run_stream`, so a temporal model sees the frames before; the lock
/// makes concurrent `run_stream` calls take turns (one stream has one order).
#[pyclass(frozen, module = "derain", name = "Pipeline")]
pub(crate) struct PyPipeline {
    inner: Pipeline,
    history: Mutex<FrameHistory>,
}

impl PyPipeline {
    fn wrap(inner: Pipeline) -> PyPipeline {
        let history = Mutex::new(FrameHistory::new(inner.frames()));
        PyPipeline { inner, history }
    }

    /// A numpy frame through one of the core's one-frame runs, detached from the interpreter,
    /// and its output as the result dict.
    fn frame_through<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
        run: fn(&Pipeline, &DynamicImage) -> derain_core::Result<PipelineOutput>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let image = image_from_array(frame, self.inner.derainer().limits())?;
        let output = py
            .detach(|| run(&self.inner, &image))
            .map_err(|err| to_py_err(py, err))?;
        output_dict(py, output)
    }
}

#[pymethods]
impl PyPipeline {
    /// Pairs two loaded models (they share their plans with the originals; nothing reloads).
    #[new]
    fn new(
        py: Python<'_>,
        derainer: &Bound<'_, PyDerainer>,
        steerer: &Bound<'_, PySteerer>,
    ) -> PyResult<Self> {
        let derainer = derainer.get().inner.clone();
        let steerer = steerer.get().inner.clone();
        let inner = Pipeline::new(derainer, steerer).map_err(|err| to_py_err(py, err))?;
        Ok(PyPipeline::wrap(inner))
    }

    /// Loads both models from their files.
    #[staticmethod]
    #[pyo3(signature = (model, steering_model, *, max_pixels = None))]
    fn load(
        py: Python<'_>,
        model: PathBuf,
        steering_model: PathBuf,
        max_pixels: Option<Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let limits = limits(max_pixels.as_ref())?;
        let inner = py
            .detach(|| {
                Pipeline::new(
                    Derainer::load(&model, limits)?,
                    Steerer::load(&steering_model, limits)?,
                )
            })
            .map_err(|err| to_py_err(py, err))?;
        Ok(PyPipeline::wrap(inner))
    }

    /// One frame through both models: a dict with `derained` ((256, 256, 3) uint8),
    /// `steering_derained_deg`, `steering_raw_deg` and `timings` (seconds per stage and total).
    fn run<'py>(&self, py: Python<'py>, frame: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyDict>> {
        self.frame_through(py, frame, Pipeline::run)
    }

    /// [`run`](Self::run) with `derained` at the frame's own size ((H, W, 3) uint8,
    /// `Derainer.derain_full`); the angles still read the contract's centre square.
    fn run_full<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyDict>> {
        self.frame_through(py, frame, Pipeline::run_full)
    }

    /// The next frame of this pipeline's stream: a temporal model derains it with the frames
    /// `run_stream` was given before (a new frame size starts the stream over; so does `reset`).
    /// The result's `history_reset` says when it started over and why.
    fn run_stream<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let image = image_from_array(frame, self.inner.derainer().limits())?;
        let output = py
            .detach(|| {
                let mut history = self.history.lock().unwrap_or_else(PoisonError::into_inner);
                self.inner.run_in_stream(&image, &mut history, None)
            })
            .map_err(|err| to_py_err(py, err))?;
        output_dict(py, output)
    }

    /// A window of consecutive frames (a list, oldest first, `frames` long) through both models:
    /// the last frame derained with the ones before, and steered on before and after.
    fn run_window<'py>(
        &self,
        py: Python<'py>,
        frames: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let window = prepared_window(py, self.inner.derainer(), frames)?;
        let output = py
            .detach(|| self.inner.run_window(&window.iter().collect::<Vec<_>>()))
            .map_err(|err| to_py_err(py, err))?;
        output_dict(py, output)
    }

    /// Forgets the stream `run_stream` has seen: its next frame starts a new one. Waits, without
    /// the GIL, for a `run_stream` in another thread to finish with the history.
    fn reset(&self, py: Python<'_>) {
        py.detach(|| {
            self.history
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .reset()
        });
    }

    /// How many consecutive frames the deraining model reads (1, or K for a temporal model).
    #[getter]
    fn frames(&self) -> usize {
        self.inner.frames()
    }

    #[getter]
    fn derainer(&self) -> PyDerainer {
        PyDerainer {
            inner: self.inner.derainer().clone(),
        }
    }

    #[getter]
    fn steerer(&self) -> PySteerer {
        PySteerer {
            inner: self.inner.steerer().clone(),
        }
    }

    fn __repr__(&self) -> String {
        format!(
            "Pipeline({:?}, {:?})",
            self.inner.derainer().info().path.display().to_string(),
            self.inner.steerer().info().path.display().to_string()
        )
    }
}

fn output_dict(py: Python<'_>, output: PipelineOutput) -> PyResult<Bound<'_, PyDict>> {
    let timings = PyDict::new(py);
    timings.set_item("preprocess", seconds(output.timings.preprocess))?;
    timings.set_item("derain", seconds(output.timings.derain))?;
    timings.set_item("steer_derained", seconds(output.timings.steer_derained))?;
    timings.set_item("steer_raw", seconds(output.timings.steer_raw))?;
    timings.set_item("total", seconds(output.timings.total()))?;
    let result = PyDict::new(py);
    result.set_item("derained", rgb_to_array(py, output.derained))?;
    result.set_item("steering_derained_deg", output.steering_derained_deg)?;
    result.set_item("steering_raw_deg", output.steering_raw_deg)?;
    result.set_item("timings", timings)?;
    result.set_item(
        "history_reset",
        output.history_reset.map(|reset| reset.as_str()),
    )?;
    Ok(result)
}
