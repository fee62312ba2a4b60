"""WFT-Pose (stage 4): pose regressors trained on the run's labels with TE-based random view
synthesis and the inter-frame geometric loss, and localization of new images.

Modules: ``models`` (regressor interface, registry, PoseNet, DFNet), ``losses`` (pose losses,
inter-frame loss), ``renderer`` (what is needed from the radiance field), ``rvs`` (view
synthesis), ``train`` (trainer), ``localize`` (inference, hloc files), ``data`` (labels, images).
Heavy imports (torch, torchvision) happen inside these modules, not here.
"""
