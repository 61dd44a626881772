"""The avatar: specs that name it (``spec``), the paper's expression transfer
(``transfer``, Eq. 9–15), colour and blending masks (``colour``, Eq. 16–17),
layers and the numpy reference compositor (``render``) and the native
compositor's Python face (``compose``)."""
