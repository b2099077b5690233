//! `Derainer`, `Steerer` and `Pipeline` as Python classes over the core's types.
//!
//! Each class is frozen (immutable once loaded) and wraps a core value that is `Send + Sync`
//! with one shared plan, so any number of Python threads may call the same object at once:
//! every call copies its frame while attached, then runs tract detached from the interpreter.

use std::path::PathBuf;
use std::time::Duration;

use derain_core::{Derainer, Limits, ModelInfo, Pipeline, PipelineOutput, Steerer};
use numpy::{PyArray3, PyArrayDyn};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::arrays::{image_from_array, rgb_to_array, tensor_from_array, tensor_to_array};
use crate::errors::{invalid_input, to_py_err};

fn limits(max_pixels: Option<u64>) -> PyResult<Limits> {
    match max_pixels {
        Some(0) => Err(invalid_input("max_pixels must be positive".to_owned())),
        Some(max_pixels) => Ok(Limits {
            max_pixels,
            ..Limits::default()
        }),
        None => Ok(Limits::default()),
    }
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

/// A loaded deraining model (derain_net or PReNet) with its contract.
#[pyclass(frozen, module = "derain", name = "Derainer")]
pub(crate) struct PyDerainer {
    inner: Derainer,
}

#[pymethods]
impl PyDerainer {
    #[new]
    #[pyo3(signature = (path, *, max_pixels = None))]
    fn new(py: Python<'_>, path: PathBuf, max_pixels: Option<u64>) -> PyResult<Self> {
        let limits = limits(max_pixels)?;
        let inner = py
            .detach(|| Derainer::load(&path, limits))
            .map_err(|err| to_py_err(py, err))?;
        Ok(PyDerainer { inner })
    }

    /// Any uint8 frame in, the derained (256, 256, 3) uint8 frame out.
    fn derain<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray3<u8>>> {
        let image = image_from_array(frame)?;
        let derained = py
            .detach(|| self.inner.derain(&image))
            .map_err(|err| to_py_err(py, err))?;
        Ok(rgb_to_array(py, derained))
    }

    /// The contract's crop and resize under this model's pixel limit.
    fn prepare<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray3<u8>>> {
        let image = image_from_array(frame)?;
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
    #[pyo3(signature = (path, *, max_pixels = None))]
    fn new(py: Python<'_>, path: PathBuf, max_pixels: Option<u64>) -> PyResult<Self> {
        let limits = limits(max_pixels)?;
        let inner = py
            .detach(|| Steerer::load(&path, limits))
            .map_err(|err| to_py_err(py, err))?;
        Ok(PySteerer { inner })
    }

    /// The steering-wheel angle in degrees (positive = right) for any uint8 frame.
    fn steer(&self, py: Python<'_>, frame: &Bound<'_, PyAny>) -> PyResult<f32> {
        let image = image_from_array(frame)?;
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
#[pyclass(frozen, module = "derain", name = "Pipeline")]
pub(crate) struct PyPipeline {
    inner: Pipeline,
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
        Ok(PyPipeline { inner })
    }

    /// Loads both models from their files.
    #[staticmethod]
    #[pyo3(signature = (model, steering_model, *, max_pixels = None))]
    fn load(
        py: Python<'_>,
        model: PathBuf,
        steering_model: PathBuf,
        max_pixels: Option<u64>,
    ) -> PyResult<Self> {
        let limits = limits(max_pixels)?;
        let inner = py
            .detach(|| {
                Pipeline::new(
                    Derainer::load(&model, limits)?,
                    Steerer::load(&steering_model, limits)?,
                )
            })
            .map_err(|err| to_py_err(py, err))?;
        Ok(PyPipeline { inner })
    }

    /// One frame through both models: a dict with `derained` ((256, 256, 3) uint8),
    /// `steering_derained_deg`, `steering_raw_deg` and `timings` (seconds per stage and total).
    fn run<'py>(&self, py: Python<'py>, frame: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyDict>> {
        let image = image_from_array(frame)?;
        let output = py
            .detach(|| self.inner.run(&image))
            .map_err(|err| to_py_err(py, err))?;
        output_dict(py, output)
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
    Ok(result)
}
