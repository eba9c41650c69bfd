"""Automatic 3D landmarking of a head scan (thesis section 4.5.4).

Stages, one concept per module:

* ``cameras``: the 42 Fibonacci-sphere cameras, roll about the view axis, the base frame's
  canonical frontal camera.
* ``detect``: dlib's HOG frontal face detector (view scores) and 68-point iBUG shape predictor.
* ``backproject``: pixels -> 3D through the depth buffer, snapped to the scan surface as
  (triangle, barycentric); points that miss the surface are recovered along their ray.
* ``align``: robust Umeyama from landmark pairs (the ``Similarity`` record is ``geometry.rigid``'s; on
  ``pipeline.geometry.rigid``).
* ``ears``: ear landmarks by registering the base mesh's rendered ear to the scan's in side
  views (OpenCV ECC on normal images).
* ``convention``: detector-convention offsets (dlib's points vs the base mesh's landmark
  vertices) and per-point noise per render modality, calibrated once on held-out synthetic
  scans and stored (``convention_offsets.npz``).
* ``calibration``: the same offsets measured on renders of the base head (grey, curvature-shaded,
  or wearing the scan's colours), cached on disk.
* ``fusion``: inverse-variance fusion of the modalities' multi-view estimates, view spread.
* ``geometric``: what the scan's surface itself says: integral mean-curvature pits and caps near
  the detections (the cheilion refinement), the pronasale as the most anterior point,
  curvature (accessibility) shading of untextured scans for the detector's second modality, the
  mid-sagittal plane and mirror-pair symmetry.
* ``model_fit``: the ICT model fitted to the aligned scan (``pipeline.face.prior``) as a per-point
  regulariser of the detections (blend weights, holes, gate).
* ``landmarker``: the estimator ``ScanLandmarker`` tying these together (scikit-learn
  convention: ``fit`` returns the estimator, the ``LandmarkResult`` is ``result_``).
* ``qa`` and ``report``: QA pictures and the HTML landmark report; ``cli``: ``scan3dmm landmarks``.
"""
